name: dynamic_light-small
description: synthetic, the circling light at 480x270, 30 frames
source: {kind: synthetic, recipe: dynamic_light, params: {frames: 30, fps: 3.125, width: 480, height: 270}}
