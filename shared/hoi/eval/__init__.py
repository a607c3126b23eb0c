"""Metrics and the benchmarks: amodal (the ablation table), speed, and 3D reconstruction."""
