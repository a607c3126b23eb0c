"""The feature encoder E of BTF warping: z = E(I). The default is the identity on RGB (pixel space), which needs
no weights; a diffusion VAE (models/diffusion.py: its 1/8-resolution latent handed over at image resolution, each
pixel carrying its cell's latent) plugs in behind the same members."""
from __future__ import annotations

from typing import Protocol

import numpy as np


class Encoder(Protocol):
    name: str  # features are at image resolution, so warping and attention read them as they read RGB

    def encode(self, rgb: np.ndarray) -> np.ndarray: ...  # uint8 [H, W, 3] -> float32 [h, w, C]

    def decode(self, z: np.ndarray) -> np.ndarray: ...  # float32 [H, W, C] (sampled at image resolution) -> uint8 RGB


class IdentityEncoder:
    name = "identity-rgb"

    def encode(self, rgb: np.ndarray) -> np.ndarray:
        return rgb.astype(np.float32) / 255.0

    def decode(self, z: np.ndarray) -> np.ndarray:
        return np.clip(np.rint(z * 255.0), 0, 255).astype(np.uint8)
