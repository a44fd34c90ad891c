name: dynamic_light
description: synthetic, 240 frames 1920x1080, a bright light circling the actor (full ground truth)
source: {kind: synthetic, recipe: dynamic_light}
