# Paper §5.2, tab:5.2ln: every method with and without LayerNorm on the encoder output.
# The paper does not say which IID-Gaussian setting the table uses; metricrl uses sigma=1, m=32
# (override with e.g. `noise_std=2`).
description: "LayerNorm ablation (tab:5.2ln): 7 methods x {without, with} LN, 6 case-study tasks, sigma=1 m=32"
group: state
base: {obs: state, distraction: gaussian, noise_std: 1, noise_dim: 32}
grid:
  task: "@case_study_tasks"
  agent: ["@methods", "@methods_ln"]
seeds: "1-12"
