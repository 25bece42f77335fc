# Coarse to fine (dm.generate_mesh): Lloyd on a random start of about n / 4^S vertices
# (at least mesh.coarse) for solver.max_steps iterations, then S 1:4 splits with
# mesh.level_steps Lloyd iterations after every mesh.max_splits of them at most and at the
# end; 100,000 vertices on the unit square.
name: generate-square
domain: {name: unit_square}
mesh: {n: 100000, kind: multilevel, seed: 0, coarse: 1500, level_steps: 60, max_splits: 3}
solver: {energy: cvt, method: cvt-lloyd, max_steps: 300}
