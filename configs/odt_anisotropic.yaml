# ODT for the quadratic u = x^T H x with a stretched H: flips give DT_H, long thin elements.
name: odt-anisotropic
domain: {name: unit_square}
mesh: {n: 2000, kind: random, seed: 0}
u: {kind: quadratic_form, H: [[1.0, 0.0], [0.0, 25.0]]}
solver: {energy: odt, max_steps: 300, rtol: 1.0e-8}
