# Paper §5.2 (Fig. 5.2DBC-normed): Huber metric loss and target trick applied to "DBC-normed with LayerNorm"
# (the figure's caption and App. text), so every variant has LayerNorm on the representation.
description: "DBC-normed with LayerNorm + Huber / target trick, 6 case-study tasks, sigma=1 m=32"
group: state
base: {obs: state, distraction: gaussian, noise_std: 1, noise_dim: 32}
grid:
  task: "@case_study_tasks"
  agent: [dbc-normed-ln, dbc-normed-huber-ln, dbc-normed-target-ln, dbc-normed-huber-target-ln]
seeds: "1-12"
