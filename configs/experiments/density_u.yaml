full: {n_cvt: 4000, n_odt: 2000, cvt_method: lbfgs, max_steps: 800, rtol: 1.0e-10}
smoke: {n_cvt: 100, n_odt: 100, cvt_method: lbfgs, max_steps: 15, rtol: 1.0e-6}
