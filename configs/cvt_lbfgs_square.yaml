# CVT by L-BFGS (optimistix), memory kept across flips.
name: cvt-lbfgs-square
domain: {name: unit_square}
mesh: {n: 2000, kind: random, seed: 0}
solver: {energy: cvt, method: lbfgs, max_steps: 500, rtol: 1.0e-10, memory: keep}
