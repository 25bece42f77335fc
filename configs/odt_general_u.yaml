# ODT for u = exp(|x|^2 / 10) on [-5, 5]^2 (seed 000 "Generalization"); flips use DT_u.
name: odt-exp-u
domain: {name: rectangle, bounds: [-5.0, -5.0, 5.0, 5.0]}
mesh: {n: 2000, kind: random, seed: 0}
u: {kind: exp_squared_norm, scale: 10.0}
solver: {energy: odt, max_steps: 300, rtol: 1.0e-8}
