# Coarse to fine (dm.generate_mesh): Lloyd on a random start of about n / 4^L vertices
# (at least mesh.coarse) for solver.max_steps iterations, then L times a 1:4 split and
# mesh.level_steps Lloyd iterations; 100,000 vertices on the unit square.
name: generate-square
domain: {name: unit_square}
mesh: {n: 100000, kind: multilevel, seed: 0, coarse: 1500, level_steps: 30}
solver: {energy: cvt, method: cvt-lloyd, max_steps: 300}
