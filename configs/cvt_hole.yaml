# Mesh-smoothing CVT (interior cells) on the square with a square hole.
name: cvt-hole
domain: {name: square_with_hole, hole: 0.5}
mesh: {n: 2000, kind: random, seed: 0}
solver: {energy: cvt, method: cvt-lloyd, max_steps: 300, rtol: 1.0e-8}
