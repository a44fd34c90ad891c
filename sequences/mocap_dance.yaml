name: mocap_dance
description: synthetic, CMU 05_01 modern dance (BVH beside a development checkout), 100 frames 960x540
source: {kind: synthetic, recipe: mocap, params: {bvh: ../../shared/data/mocap/cmu_05_01_dance_mocapnet.bvh, frames: 100, width: 960, height: 540, bvh_start: 100}}
