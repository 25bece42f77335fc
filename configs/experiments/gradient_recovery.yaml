full: {n: 1000, half_width: 5.0, scale: 10.0, quad_degree: 10, seed: 0, method: odt-fixed-point, max_steps: 1000, rtol: 1.0e-14, n_records: 16, polish_rtol: 1.0e-12, quality_reference: true}
smoke: {n: 60, half_width: 5.0, scale: 10.0, quad_degree: 10, seed: 0, method: odt-fixed-point, max_steps: 40, rtol: 1.0e-14, n_records: 4, polish_rtol: 1.0e-12, quality_reference: false}
