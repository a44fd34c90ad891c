"""Pydantic v2 models shared by every layer: sequence specs, edits, task params, manifests.

Nothing here computes anything; models only validate and (de)serialise.
"""
