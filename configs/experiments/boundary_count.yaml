full: {sizes: [10000], seeds: [0, 1, 2], methods: [lbfgs, cvt-lloyd], steps: 300}
smoke: {sizes: [400], seeds: [0], methods: [lbfgs], steps: 20}
