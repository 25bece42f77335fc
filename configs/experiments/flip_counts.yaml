full: {sizes: [10, 30, 100, 300, 1000, 3000, 10000], seeds: 3, stretch: 1.0e4}
smoke: {sizes: [10, 30, 100], seeds: 1, stretch: 1.0e4}
