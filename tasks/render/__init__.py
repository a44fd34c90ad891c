"""Rendering with Embree: visibility, G-buffers, Lambertian shading with shadows, AO, AA."""
