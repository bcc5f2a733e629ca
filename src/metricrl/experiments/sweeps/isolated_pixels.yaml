# Paper App. (fig:5.3iso_id_vidgray_agent - fig:5.3iso_ood_vid): the isolated setting on "six pixel-based DMC
# tasks" with gray and colour video, DF of phi~ (and of the agent's phi) in ID and OOD evaluation. The paper does
# not name the six tasks: metricrl uses the three case-study tasks that are pixel tasks (cartpole/balance,
# walker/run, hopper/hop) and cheetah/run, walker/walk, finger/spin; change them with filter= or your own file.
# On pixels the encoders already end in LayerNorm, so the "-ln" rows of the state sweep are the same agents
# (except SimSR's, whose phi_tilde is L2-normalised: -ln adds LN after it), and
# the acting agent is plain `sac` (its runs are those of pixel_id; `sac-ln` would train the same agent again).
description: "isolated metric estimation on pixels: video_gray / video, 6 pixel tasks, base SAC (LN), phi~ objectives"
group: pixel
base: {obs: pixels}
grid:
  task: [cartpole/balance, walker/run, hopper/hop, cheetah/run, walker/walk, finger/spin]
  distraction: [video_gray, video]
  agent:
    - sac                  # on pixels sac already ends in LayerNorm: the base SAC + LN of the state rows
    - [isolated-dbc, isolated-dbc-normed, isolated-mico, isolated-simsr, isolated-zp, isolated-deepmdp]
    - [isolated-dbc-zp, isolated-dbc-normed-zp, isolated-mico-zp, isolated-simsr-zp]
seeds: "1-5"
