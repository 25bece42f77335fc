# Coarse to fine (dm.generate_mesh): L-BFGS (the safeguarded one, generate_mesh's CVT
# default) on a random start of about n / 4^S vertices (at least mesh.coarse) for
# solver.max_steps iterations, then S 1:4 splits with mesh.level_steps iterations after
# every mesh.max_splits of them at most and at the end; 100,000 vertices on the unit
# square. solver.method=cvt-lloyd gives the Lloyd levels.
name: generate-square
domain: {name: unit_square}
mesh: {n: 100000, kind: multilevel, seed: 0, coarse: 1500, level_steps: 60, max_splits: 3}
solver: {energy: cvt, method: lbfgs, max_steps: 300}
