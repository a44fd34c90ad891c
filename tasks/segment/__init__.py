"""Silhouette segmentation (thesis §3.3): learned likelihood look-up tables and a graph cut."""
