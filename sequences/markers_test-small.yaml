name: markers_test-small
description: synthetic, the marker suit in 16 frames of continuous motion (for tests)
source: {kind: synthetic, recipe: markers, params: {frames: 16, fps: 5, seed: 1, truth_keyframes: 4, random_motion: {every_s: 1.0, seed: 1, yaw_deg: [-30, 30]}}}
markers: {train: markers_train-small}
segment: {camera: static, scale: 0.5}
