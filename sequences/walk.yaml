name: walk
description: synthetic, 150 frames 1920x1080, walking along a curve in a loose shirt, slowly panning camera (full ground truth)
source: {kind: synthetic, recipe: walk}
