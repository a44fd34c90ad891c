"""Ingest: decode footage into per-frame `(H, W, 3) uint8` RGB arrays, and the sequence camera.

These are the one place tasks read files: the footage itself, named by path and keyed by
the file's content digest, so moving a file changes nothing and changing a byte changes all.
"""
