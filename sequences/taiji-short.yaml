name: taiji-short
description: the first 150 frames of taiji (one man, tai-chi form indoors, static camera, 1280x720; footage beside the repository)
source:
  kind: video
  path: ../../shared/data/real/taiji/taiji.mp4
frames: {start: 0, stop: 150}
