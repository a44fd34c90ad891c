# what a user gives for this clip: rectangles around the actor on a few frames (GrabCut cuts
# the silhouette inside them) and the initial pose at the first frame
mask_keyframes:
  - {frame: 0, rect: [520, 40, 270, 680]}
  - {frame: 100, rect: [460, 80, 320, 640]}
  - {frame: 200, rect: [360, 30, 320, 690]}
  - {frame: 300, rect: [350, 70, 320, 650]}
  - {frame: 400, rect: [300, 50, 290, 670]}
pose_keyframes:
  - {frame: 0, preset: mountain}
