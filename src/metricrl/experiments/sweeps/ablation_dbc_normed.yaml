# Paper §5.2 (Fig. 5.2DBC-normed): Huber metric loss and target trick applied to DBC-normed.
description: "DBC-normed + Huber / target trick, 6 case-study tasks, sigma=1 m=32"
group: state
base: {obs: state, distraction: gaussian, noise_std: 1, noise_dim: 32}
grid:
  task: "@case_study_tasks"
  agent: [dbc-normed, dbc-normed-huber, dbc-normed-target, dbc-normed-huber-target]
seeds: "1-12"
