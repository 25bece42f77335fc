full: {n: 40, n_random: 300, seed: 0, min_eig: 0.05}
smoke: {n: 12, n_random: 20, seed: 0, min_eig: 0.05}
