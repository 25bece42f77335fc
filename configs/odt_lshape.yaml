# ODT on the L-shaped domain (constrained Delaunay start from Triangle).
name: odt-lshape
domain: {name: l_shape}
mesh: {n: 2000, kind: random, seed: 0}
solver: {energy: odt, max_steps: 300, rtol: 1.0e-8}
