name: mocap_walk
description: synthetic, a captured neutral walk (BVH beside a development checkout) performed in the room, 60 frames 960x540
source: {kind: synthetic, recipe: mocap, params: {bvh: ../../shared/data/mocap/xia_neutral_walk_01_000.bvh, frames: 60, width: 960, height: 540}}
