name: markers_train
description: synthetic, the actor in the marker suit (thesis ch. 3) in 3000 frames of random poses from the pose library (a new one every 0.4 s, spine bent as a whole, joints jittered), 640x360 (training data for the marker regressors)
source: {kind: synthetic, recipe: markers, params: {frames: 3000, random_motion: {every_s: 0.4, seed: 0, yaw_deg: [-60, 60]}}}
markers: {}
segment: {camera: static, scale: 0.5}
