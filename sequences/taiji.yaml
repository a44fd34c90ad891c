name: taiji
description: one man, tai-chi form indoors, static camera, 1280x720, 412 frames (development footage beside the repository)
source:
  kind: video
  path: ../../shared/data/real/taiji/taiji.mp4
