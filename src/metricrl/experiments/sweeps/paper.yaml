# The paper's 370 task configurations (reference-facts §9.6): 200 state IID (20 tasks x 10 noises) +
# 84 pixel ID (14 x 6) + 30 state random projection (6 x 5) + 56 pixel OOD (14 x 4).
# Runs shared between parts (sigma=1/m=32 of the two state sweeps; pixel OOD = pixel ID image/video
# runs) live in one run directory and are trained once.
description: "the paper's benchmark: 370 task configurations (state IID, pixel ID, random projection, pixel OOD)"
sweeps: [state_noise_std, state_noise_dim, pixel_id, state_rp, pixel_ood]
