# keyframe masks taken from the ground truth, as a user would draw them
mask_keyframes:
  - {frame: 0, mask: ../../shared/data/real/davis_dance_twirl/masks/00000.png}
  - {frame: 45, mask: ../../shared/data/real/davis_dance_twirl/masks/00045.png}
  - {frame: 89, mask: ../../shared/data/real/davis_dance_twirl/masks/00089.png}
