name: yoga-small
description: synthetic, the yoga routine at 480x270, 30 frames spanning it (for tests)
source: {kind: synthetic, recipe: yoga, params: {frames: 30, fps: 2.5, width: 480, height: 270}}
cloth: {settle_frames: 5}
