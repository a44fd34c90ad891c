"""Marker-suit pose estimation (thesis ch. 3): pattern, detection, descriptors, regression."""
