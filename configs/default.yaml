# The built-in default (what `diffmesh run` does with no arguments): ODT on the unit square.
name: odt-square
domain: {name: unit_square}
mesh: {n: 2000, kind: random, seed: 0}
solver: {energy: odt, method: odt-fixed-point, max_steps: 300, rtol: 1.0e-8}
