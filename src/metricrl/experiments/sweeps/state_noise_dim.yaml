# Paper §5.1 (b): state-based IID Gaussian noise, dimension sweep at sigma = 1.
description: "state IID Gaussian, noise_dim in {2,16,32,64,128}, noise_std=1 (Fig. 5.1 middle row)"
group: state
base: {obs: state, distraction: gaussian, noise_std: 1}
grid:
  task: "@state_tasks"
  noise_dim: [2, 16, 32, 64, 128]
  agent: "@methods"
seeds: "1-12"
