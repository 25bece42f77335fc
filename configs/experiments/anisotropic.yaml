full: {n: 1500, stretch: 5.0, max_steps: 300, rtol: 1.0e-8}
smoke: {n: 100, stretch: 5.0, max_steps: 15, rtol: 1.0e-6}
