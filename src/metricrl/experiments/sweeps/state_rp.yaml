# Paper §5.2 (Fig. 5.2RP): IID Gaussian noise with random projection, methods with LayerNorm, 6 case-study tasks.
description: "state random projection, noise_std in {0.2,1,2,4,8}, noise_dim=32, LayerNorm methods, 6 case-study tasks"
group: state
base: {obs: state, distraction: random_projection, noise_dim: 32}
grid:
  task: "@case_study_tasks"
  noise_std: [0.2, 1, 2, 4, 8]
  agent: "@methods_ln"
seeds: "1-12"
