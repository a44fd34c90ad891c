name: markers_train-small
description: synthetic, the marker suit in 80 random poses (for tests)
source: {kind: synthetic, recipe: markers, params: {frames: 80, fps: 5, truth_keyframes: 10, random_motion: {every_s: 0.2, seed: 0, yaw_deg: [-45, 45]}}}
markers: {}
segment: {camera: static, scale: 0.5}
