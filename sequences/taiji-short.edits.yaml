# what a user gives for this clip: rectangles around the actor on two frames (GrabCut cuts the
# silhouette inside them) and the initial pose at the first frame
mask_keyframes:
  - {frame: 0, rect: [520, 40, 270, 680]}
  - {frame: 100, rect: [460, 80, 320, 640]}
pose_keyframes:
  - {frame: 0, preset: mountain}
