# CVT with a density that jumps from 1 to 16 across x = 0.5 (point density ~ rho^(1/2)).
name: cvt-density
domain: {name: unit_square}
mesh: {n: 2000, kind: jittered, seed: 0}
rho: {kind: tanh_front, normal: [1.0, 0.0], offset: 0.5, width: 0.02, low: 1.0, high: 16.0}
solver: {energy: cvt, method: lbfgs, max_steps: 400, rtol: 1.0e-10, quad_degree: 6}
