description: "every experiment of the paper: the benchmark plus the §5.2 ablations and the §5.3 isolated setting (state; pixels: isolated_pixels)"
sweeps: [paper, ablation_ln, ablation_dbc_normed, ablation_simsr_zp, isolated]
