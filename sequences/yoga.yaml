name: yoga
description: synthetic, 299 frames 1920x1080 at 25 fps, static camera, slow yoga routine turning under two coloured lights (full ground truth)
source: {kind: synthetic, recipe: yoga}
