# Paper §5.2 (Fig. 5.2simsr): ZP / RP ablation of SimSR.
description: "SimSR ZP/RP ablation (SimSR, Basic, Basic no ZP, with RP), 6 case-study tasks, sigma=1 m=32"
group: state
base: {obs: state, distraction: gaussian, noise_std: 1, noise_dim: 32}
grid:
  task: "@case_study_tasks"
  agent: [simsr, simsr-basic, simsr-basic-nozp, simsr-withrp]
seeds: "1-12"
