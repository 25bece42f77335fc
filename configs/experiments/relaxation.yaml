full:
  sizes: [10000]
  seeds: [0, 1, 2]
  cases:
    - [cvt-lloyd, 1.0, 300]
    - [cvt-lloyd, 1.5, 300]
    - [cvt-lloyd, 1.8, 300]
    - [cvt-lloyd, 1.0, 600]
    - [cvt-lloyd, 1.8, 600]
    - [nonlinear-cg, 1.0, 300]
    - [nonlinear-cg, 1.8, 300]
    - [lbfgs, 1.0, 300]
    - [lbfgs, 1.8, 300]
smoke:
  sizes: [400]
  seeds: [0]
  cases:
    - [cvt-lloyd, 1.0, 20]
    - [cvt-lloyd, 1.8, 20]
