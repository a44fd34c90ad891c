"""Compositing: the warped garment layer over the source frame, with the body's occlusion and
the garment's shadow, anti-aliased in linear light."""
