name: markers_test
description: synthetic, the marker suit in 300 frames of continuous motion with an unseen seed (evaluation of the marker regressors trained on markers_train)
source: {kind: synthetic, recipe: markers, params: {frames: 300, seed: 1, random_motion: {every_s: 1.2, seed: 1, yaw_deg: [-45, 45]}}}
markers: {train: markers_train}
segment: {camera: static, scale: 0.5}
