# Paper §5.1 (a): state-based IID Gaussian noise, sigma sweep at m = 32, 20 state tasks, 7 methods, 12 seeds.
description: "state IID Gaussian, noise_std in {0.2,1,2,4,8}, noise_dim=32 (Fig. 5.1 top row)"
group: state          # run dirs shared with the other state sweeps (sigma=1, m=32 appears in both sweeps)
base: {obs: state, distraction: gaussian, noise_dim: 32}
grid:
  task: "@state_tasks"
  noise_std: [0.2, 1, 2, 4, 8]
  agent: "@methods"
seeds: "1-12"
