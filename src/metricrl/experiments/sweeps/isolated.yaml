# Paper §5.3 (Fig. 5.3compared): isolated metric estimation. The acting agent is SAC with LayerNorm;
# the isolated encoder phi~ is trained by (i) a metric loss, ZP alone, or ZP + RP, (ii) the same with
# LayerNorm on phi~, (iii) LayerNorm on phi~ and ZP added to each metric loss. "phi~ trained by the
# Q loss" is the DF of the SAC-LN agent's own encoder (agent sac-ln).
description: "isolated metric estimation: base SAC+LN; phi~ objectives; with/without LN on phi~; 6 case-study tasks"
group: state
base: {obs: state, distraction: gaussian, noise_std: 1, noise_dim: 32}
grid:
  task: "@case_study_tasks"
  agent:
    - sac-ln
    # (i) without LayerNorm on phi~
    - [isolated-dbc, isolated-dbc-normed, isolated-mico, isolated-simsr, isolated-zp, isolated-deepmdp]
    # (ii) with LayerNorm on phi~
    - [isolated-dbc-ln, isolated-dbc-normed-ln, isolated-mico-ln, isolated-simsr-ln, isolated-zp-ln, isolated-deepmdp-ln]
    # (iii) with LayerNorm on phi~, metric loss + ZP
    - [isolated-dbc-zp-ln, isolated-dbc-normed-zp-ln, isolated-mico-zp-ln, isolated-simsr-zp-ln]
seeds: "1-12"
