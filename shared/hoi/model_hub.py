"""`hoi models pull NAME DIR`: the one command that downloads weights, from the models' official hub.

Nothing else in hoi fetches anything: backends take local directories, and a missing one is an error that says so.
"""
from __future__ import annotations

from pathlib import Path

MODELS = {
    "sd-inpainting": ("stable-diffusion-v1-5/stable-diffusion-inpainting",
                      "Stable Diffusion inpainting: completer diffusion:DIR and encoder vae:DIR"),
    "clip-vit-b32": ("openai/clip-vit-base-patch32", "CLIP for the CLIP and TC scores: HOI_CLIP_MODEL=DIR"),
}


def pull(name: str, out: str | Path) -> Path:
    if name not in MODELS:
        raise ValueError(f"unknown model {name!r}; known: " + ", ".join(f"{k} ({v[1]})" for k, v in MODELS.items()))
    repo = MODELS[name][0]
    try:
        from huggingface_hub import snapshot_download
    except ImportError:
        raise ValueError("downloading needs huggingface_hub: pip install 'hoi-amodal[diffusion]'") from None
    try:
        return Path(snapshot_download(repo_id=repo, local_dir=str(out)))
    except Exception as e:  # offline, refused, or not found: one clear message
        raise ValueError(f"cannot fetch {name} ({repo}) from the Hugging Face hub: {type(e).__name__}: {e}. "
                         f"Offline? Copy a diffusers/transformers directory of it to {out} by hand.") from None
