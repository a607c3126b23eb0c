"""Learned backends behind the method's interfaces: the hub (names, layouts, pull), the factories that build a
backend from its config name (backends), diffusion (SD VAE and inpainting), RAFT, SAM 2 and CLIP."""
