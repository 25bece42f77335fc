full:
  n: 2000
  seed: 0
  max_steps: 600
  chunk: 50
  rtol: 1.0e-11
  flips: [every, never]
  odt_methods: [odt-fixed-point, lbfgs, bfgs, nonlinear-cg, gradient-descent]
  cvt_methods: [cvt-lloyd, lbfgs, nonlinear-cg]
smoke:
  n: 100
  seed: 0
  max_steps: 15
  chunk: 5
  rtol: 1.0e-6
  flips: [every]
  odt_methods: [odt-fixed-point, lbfgs]
  cvt_methods: [cvt-lloyd, lbfgs]
