pose_keyframes:
  - {frame: 0, preset: walk_contact_l}
