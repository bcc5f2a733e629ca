description: "every experiment of the paper: the benchmark plus the §5.2 ablations and §5.3 isolated setting"
sweeps: [paper, ablation_ln, ablation_dbc_normed, ablation_simsr_zp, isolated]
