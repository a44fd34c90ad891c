name: davis_dance_twirl
description: dancer twirling outdoors, panning hand-held camera, 854x480, 90 frames (development footage beside the repository)
source:
  kind: images
  path: ../../shared/data/real/davis_dance_twirl/frames
  pattern: "*.jpg"
fps: 24
masks: ../../shared/data/real/davis_dance_twirl/masks
