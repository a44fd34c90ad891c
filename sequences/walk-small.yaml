name: walk-small
description: synthetic, the walk at 480x270, 30 frames
source: {kind: synthetic, recipe: walk, params: {frames: 30, fps: 5.0, width: 480, height: 270}}
