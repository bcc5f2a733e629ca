# Paper §5.4: OOD evaluation, 14 pixel tasks x 4 natural backgrounds (held-out media at eval time).
# Same training runs as pixel_id (group: pixel): every run with held-out media logs return_ood / df_ood.
description: "pixel OOD evaluation (images_gray, images, video_gray, video); shares runs with pixel_id"
group: pixel
base: {obs: pixels}
grid:
  task: "@pixel_tasks"
  distraction: [images_gray, images, video_gray, video]
  agent: "@methods"
seeds: "1-5"
