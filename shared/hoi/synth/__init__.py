"""Sequences with exact ground truth: the procedural scene, its triangle z-buffer, and real footage with a
composited occluder."""
