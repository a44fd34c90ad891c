"""Image-space alignment of the garment layer to the actor (thesis §6.2.2–6.2.3): optical flow
of the video, pixel trajectories from fit keyframes, the motion correction D = T_I − T_B, the
silhouette warp, and the single backward warp field that combines them."""
