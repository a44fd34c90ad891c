name: markers_test
description: synthetic, the marker suit in 900 frames (36 s, 45 random key poses) of continuous motion with an unseen seed (evaluation of the marker regressors trained on markers_train)
source: {kind: synthetic, recipe: markers, params: {frames: 900, seed: 1, random_motion: {every_s: 0.8, seed: 1, yaw_deg: [-45, 45]}}}
markers: {train: markers_train}
segment: {camera: static, scale: 0.5}
