description: "the benchmark plus the §5.2 ablations and the state §5.3 isolated setting (the appendix's pixel isolated runs: isolated_pixels, not included)"
sweeps: [paper, ablation_ln, ablation_dbc_normed, ablation_simsr_zp, isolated]
