# CVT by Lloyd's method on the unit square (cells clipped exactly to the square).
name: cvt-lloyd-square
domain: {name: unit_square}
mesh: {n: 2000, kind: random, seed: 0}
solver: {energy: cvt, method: cvt-lloyd, max_steps: 500, rtol: 1.0e-8}
