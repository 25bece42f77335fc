full: {sizes: [250, 500, 1000, 2000, 4000, 8000, 16000], max_steps: 300, rtol: 1.0e-8}
smoke: {sizes: [100, 200], max_steps: 15, rtol: 1.0e-6}
