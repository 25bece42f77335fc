# Coarse to fine (dm.generate_mesh): host Lloyd (NumPy, nothing compiled; mesh.coarse_solver
# auto|host|loop) on a random start of about n / 4^S vertices (at least mesh.coarse) for
# solver.max_steps iterations, then S 1:4 splits with mesh.level_steps iterations of
# L-BFGS (the safeguarded one, generate_mesh's CVT default) after every mesh.max_splits of
# them at most and at the end; 100,000 vertices on the unit square. solver.method=cvt-lloyd
# gives Lloyd levels; mesh.coarse_solver=loop compiles the coarse level with it too.
name: generate-square
domain: {name: unit_square}
mesh: {n: 100000, kind: multilevel, seed: 0, coarse: 1500, level_steps: 50, max_splits: 3}
solver: {energy: cvt, method: lbfgs, max_steps: 300}
