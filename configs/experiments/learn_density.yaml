# experiments/learn_density.py: a sum of Gaussians learned through the implicit derivative of
# the optimised ODT mesh, against uniform, metric and u = f ODT meshes (issue 15 item 5).
# learn_max_steps: loop iterations per outer step (warm: each starts from the last mesh)
# parametrization: log (log rho = sum of Gaussians) | amplitude (rho = floor + sum exp(theta_k) Gaussians; floor only here)
# optimizer: gd (normalised steps of lr, halved on an increase) | adam (constant lr); boundary: trace | hold (optimized_points)
full: {half_width: 5.0, scale: 10.0, quad_degree: 6, n_gauss: 96, grid: 8, parametrization: log, optimizer: gd, boundary: trace, floor: 1.0e-3, start: random, n_learn: 500, learn_seed: 0, outer_steps: 20, lr: 1.0, learn_max_steps: 100, polish_rtol: 1.0e-6, polish_max_steps: 200, max_steps: 300, n_eval: [250, 500, 1000, 2000, 4000], eval_seeds: [1]}
smoke: {half_width: 5.0, scale: 10.0, quad_degree: 6, n_gauss: 32, grid: 3, parametrization: log, optimizer: gd, boundary: trace, floor: 1.0e-3, start: random, n_learn: 60, learn_seed: 0, outer_steps: 2, lr: 0.25, learn_max_steps: 10, polish_rtol: 1.0e-6, polish_max_steps: 200, max_steps: 20, n_eval: [60], eval_seeds: [1]}
