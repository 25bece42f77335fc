full:
  n: 2000
  max_steps: 500
  rtol: 1.0e-9
  domains: [square, l_shape, hole]
  methods: [[odt, odt-fixed-point], [odt, lbfgs], [cvt, cvt-lloyd], [cvt, lbfgs]]
smoke:
  n: 100
  max_steps: 15
  rtol: 1.0e-6
  domains: [square]
  methods: [[odt, odt-fixed-point], [cvt, lbfgs]]
