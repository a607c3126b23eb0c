"""Which backends need weights, where they are, and `hoi models pull NAME DIR`, the one command that downloads them.

Nothing else in hoi fetches anything: a learned backend is named in the config with a local path, as
`KIND:PATH` (`raft-small:/models/raft_small.pth`, `vae:/models/sd-inpainting`, `diffusion:/models/sd-inpainting`),
and a missing one is an error that says so. The job service checks a job's models against what its workers
reported at start (`scan` of their HOI_MODELS_DIR), so a missing weight fails the submission, not a worker.
"""
from __future__ import annotations

import os
from pathlib import Path

# KIND of a KIND:PATH backend -> (config role, stage that loads it, what PATH must hold)
KINDS = {
    "raft-small": ("flow", "flow", "a RAFT-small checkpoint file"),
    "raft-large": ("flow", "flow", "a RAFT-large checkpoint file"),
    "vae": ("encoder", "inpainting", "a diffusers directory with vae/"),
    "diffusion": ("completer", "inpainting", "a diffusers inpainting directory (unet/ vae/ text_encoder/ ...)"),
}
PLAIN = {"flow": ("dis-ultrafast", "dis-fast", "dis-medium"), "encoder": ("identity", "identity-rgb"),
         "completer": ("temporal", "spatial", "spatial-target")}
DIFFUSERS_NEEDS = {"vae": ("vae",), "diffusion": ("unet", "vae", "text_encoder", "tokenizer", "scheduler")}


def parse(role: str, name: str) -> tuple[str, str] | None:
    """(kind, normalised path) of a learned backend, None for a weightless one; ValueError for an unknown name."""
    if name in PLAIN[role]:
        return None
    kind, sep, path = name.partition(":")
    if not sep or KINDS.get(kind, ("",))[0] != role or not path:
        learned = [f"{k}:PATH" for k, v in KINDS.items() if v[0] == role]
        raise ValueError(f"unknown {role} {name!r}; available: {', '.join(PLAIN[role] + tuple(learned))}")
    return kind, os.path.normpath(path)


_LOADED: dict[str, object] = {}


def loaded(name: str, build):
    """The learned backend named `name` (KIND:PATH), built by build() once per process: its weights are loaded
    once, whatever number of chunks and frames use it."""
    if name not in _LOADED:
        _LOADED[name] = build()
    return _LOADED[name]


def required(config) -> dict[str, list[str]]:
    """The learned backends a pipeline config names, by the stage whose workers load them."""
    out: dict[str, list[str]] = {}
    for role in ("flow", "encoder", "completer"):
        parsed = parse(role, getattr(config, role))
        if parsed:
            out.setdefault(KINDS[parsed[0]][1], []).append(f"{parsed[0]}:{parsed[1]}")
    return out


def check(kind: str, path: str | Path) -> Path:
    """PATH's layout for KIND, checked without loading anything (and without the backend's package)."""
    root = Path(path)
    if kind in DIFFUSERS_NEEDS:
        missing = [n for n in DIFFUSERS_NEEDS[kind] if not (root / n).is_dir()]
        if missing:
            raise ValueError(f"{root}: not a diffusers model directory (missing {', '.join(m + '/' for m in missing)});"
                             " weights are not downloaded at run time (see `hoi models pull`)")
    elif not root.is_file():
        raise ValueError(f"{root}: not found; expected {KINDS[kind][2]}; weights are not downloaded at run time "
                         "(see `hoi models pull`)")
    return root


def _importable(module: str) -> bool:
    try:
        __import__(module)
        return True
    except Exception:  # not installed, or built for another torch
        return False


def scan(models_dir: str | Path | None) -> list[str]:
    """The KIND:PATH backends this machine can run from models_dir: each entry whose layout fits a kind, where that
    kind's package imports. A RAFT file says its size in its name (as `hoi models pull` writes it)."""
    if not models_dir or not Path(models_dir).is_dir():
        return []
    found = []
    has_diffusers, has_torchvision = _importable("diffusers"), _importable("torchvision.models.optical_flow")
    for entry in sorted(Path(models_dir).iterdir()):
        path = os.path.normpath(entry)
        if entry.is_dir() and has_diffusers:
            found += [f"{k}:{path}" for k, needs in DIFFUSERS_NEEDS.items() if all((entry / n).is_dir() for n in needs)]
        elif entry.is_file() and entry.suffix in (".pth", ".pt") and has_torchvision:
            found += [f"{k}:{path}" for k in ("raft-small", "raft-large") if k.replace("-", "_") in entry.name]
    return found


# NAME -> (where it comes from, what it is for); "hf:" is a Hugging Face repository, "torchvision:" a weights enum
MODELS = {
    "sd-inpainting": ("hf:stable-diffusion-v1-5/stable-diffusion-inpainting",
                      "Stable Diffusion inpainting: completer diffusion:DIR and encoder vae:DIR"),
    "clip-vit-b32": ("hf:openai/clip-vit-base-patch32", "CLIP for the CLIP and TC scores: HOI_CLIP_MODEL=DIR"),
    "raft-small": ("torchvision:Raft_Small_Weights", "RAFT small: flow raft-small:DIR/raft_small.pth"),
    "raft-large": ("torchvision:Raft_Large_Weights", "RAFT large: flow raft-large:DIR/raft_large.pth"),
    "sam2.1-hiera-tiny": ("hf:facebook/sam2.1-hiera-tiny",
                          "SAM 2.1 tiny for `hoi segment --sam2 DIR/sam2.1_hiera_tiny.pt`"),
    "sam2.1-hiera-large": ("hf:facebook/sam2.1-hiera-large",
                           "SAM 2.1 large for `hoi segment --sam2 DIR/sam2.1_hiera_large.pt`"),
}


def pull(name: str, out: str | Path) -> Path:
    if name not in MODELS:
        raise ValueError(f"unknown model {name!r}; known: " + ", ".join(f"{k} ({v[1]})" for k, v in MODELS.items()))
    source, _, ref = MODELS[name][0].partition(":")
    out = Path(out)
    try:
        if source == "hf":
            try:
                from huggingface_hub import model_info, snapshot_download
            except ImportError:
                raise ValueError("downloading needs huggingface_hub: pip install 'hoi-amodal[diffusion]'") from None
            # offline, snapshot_download returns a non-empty local_dir as if it had fetched it (with a warning):
            # asking the hub first makes that the clear error below
            model_info(ref)
            return Path(snapshot_download(repo_id=ref, local_dir=str(out)))
        try:
            from torchvision.models import optical_flow
        except Exception as e:
            raise ValueError(f"{name} needs torchvision: pip install 'hoi-amodal[flow]' ({e})") from None
        import torch

        url = getattr(optical_flow, ref).DEFAULT.url
        out.mkdir(parents=True, exist_ok=True)
        dest = out / f"{name.replace('-', '_')}.pth"
        torch.hub.download_url_to_file(url, str(dest), progress=True)
        return dest
    except ValueError:
        raise
    except Exception as e:  # offline, refused, or not found: one clear message
        raise ValueError(f"cannot fetch {name} ({ref}): {type(e).__name__}: {e}. "
                         f"Offline? Copy the files of {ref} to {out} by hand.") from None
