"""The one place that turns a config name into a backend: the weightless defaults of hoi.amodal, or a learned one
from this package, loaded once per process.

It is the only module that imports both sides, so the defaults never import the learned backends (which import the
defaults' interfaces) and hoi.amodal imports this module only inside the functions that build a backend.
"""
from __future__ import annotations

from ..amodal.completion import Completer, SpatialCompleter, SpatialTargetCompleter, TemporalCompleter
from ..amodal.encoders import Encoder, IdentityEncoder
from ..amodal.flow import DISFlow, FlowBackend
from .hub import loaded


def make_flow(name: str) -> FlowBackend:
    """'dis-fast', 'dis-medium', 'dis-ultrafast' (default backends), or 'raft-small:FILE' / 'raft-large:FILE' for
    torchvision's RAFT from a local checkpoint (loaded once per process)."""
    if name.startswith("dis-"):
        return DISFlow(name[4:])
    kind, sep, path = name.partition(":")
    if sep and kind in ("raft-small", "raft-large"):
        from .raft import RAFTFlow

        return loaded(name, lambda: RAFTFlow(kind[5:], path))
    raise ValueError(f"unknown flow backend {name!r}; available: dis-ultrafast, dis-fast, dis-medium, "
                     "raft-small:FILE, raft-large:FILE")


def make_encoder(name: str) -> Encoder:
    """'identity' (default), or 'vae:DIR' for a Stable Diffusion VAE in a local diffusers directory (loaded once
    per process)."""
    if name in ("identity", "identity-rgb"):
        return IdentityEncoder()
    if name.startswith("vae:"):
        from .diffusion import VAEEncoder

        return loaded(name, lambda: VAEEncoder(name[4:]))
    raise ValueError(f"unknown encoder {name!r}; available: identity, vae:DIR")


def make_completer(name: str, encoder: Encoder) -> Completer:
    """'temporal' (default), 'spatial' or 'spatial-target' (per-frame baselines: Telea from the whole frame or from
    the target's own pixels), or 'diffusion:DIR' for Stable Diffusion inpainting from a local
    diffusers directory (loaded once per process)."""
    if name == "temporal":
        return TemporalCompleter(encoder)
    if name == "spatial":
        return SpatialCompleter()
    if name == "spatial-target":
        return SpatialTargetCompleter()
    if name.startswith("diffusion:"):
        from .diffusion import DiffusionCompleter

        return loaded(name, lambda: DiffusionCompleter(name[len("diffusion:"):], encoder))
    raise ValueError(f"unknown completer {name!r}; available: temporal, spatial, spatial-target, diffusion:DIR")
