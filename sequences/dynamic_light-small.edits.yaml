pose_keyframes:
  - {frame: 0, preset: mountain}
