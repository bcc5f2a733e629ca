# Paper §5.1: 14 pixel tasks x 6 background settings, ID evaluation (Fig. 5.1 bottom row).
description: "pixel backgrounds (none, images_gray, images, video_gray, video, noise), ID evaluation"
group: pixel          # the image/video runs also log OOD returns: pixel_ood reuses them
base: {obs: pixels}
grid:
  task: "@pixel_tasks"
  distraction: [none, images_gray, images, video_gray, video, noise]
  agent: "@methods"
seeds: "1-5"
