"""Promptable segmentation, for input that comes without masks: SAM 2's video predictor, prompted on one frame with
a box and/or clicks for the target and for the occluder, propagated forwards and backwards through the video, and
written in the data-contract layout (`masks/target/`, `masks/occluder/`), so the rest of the pipeline is unchanged.

The target's mask is its *visible* part: where SAM 2's two masks overlap, the occluder wins (it is in front).
Weights come from a local SAM 2 checkpoint (`hoi models pull sam2.1-hiera-tiny DIR`); its model config is inferred
from the file name (sam2.1_hiera_tiny.pt -> configs/sam2.1/sam2.1_hiera_t.yaml) or given. Install with
`pip install 'hoi-amodal[sam2]'`. GPU when there is one (bfloat16 autocast, as SAM 2 is meant to run), else CPU.
"""
from __future__ import annotations

import re
import shutil
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import cv2
import numpy as np

from ..contract import InputError, encode_png, frame_name, load_sequence

ROLES = ("target", "occluder")


@dataclass
class Prompt:
    """What the user marked of one object on the prompt frame, in pixels."""

    box: tuple[float, float, float, float] | None = None  # x0, y0, x1, y1
    points: list[tuple[float, float]] = field(default_factory=list)  # on the object
    negative: list[tuple[float, float]] = field(default_factory=list)  # not on it

    def check(self, role: str, width: int, height: int) -> None:
        if self.box is None and not self.points:
            raise InputError(f"{role} prompt: give a box or at least one point on the {role}")
        if self.box is not None:
            x0, y0, x1, y1 = self.box
            if not (0 <= x0 < x1 <= width and 0 <= y0 < y1 <= height):
                raise InputError(f"{role} box {self.box}: needs 0 <= x0 < x1 <= {width} and 0 <= y0 < y1 <= {height}")
        for x, y in self.points + self.negative:
            if not (0 <= x < width and 0 <= y < height):
                raise InputError(f"{role} point ({x}, {y}) is outside the {width}x{height} frame")


def parse_numbers(text: str, n: int, what: str) -> tuple[float, ...]:
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        values = ()
    if len(values) != n:
        raise InputError(f"{what} {text!r}: expected {n} comma-separated numbers")
    return values


_CONFIG_SIZES = {"tiny": "t", "small": "s", "base_plus": "b+", "large": "l"}


def config_for(checkpoint: Path) -> str:
    """SAM 2's model config for a checkpoint named as Meta publishes them (sam2[.1]_hiera_{tiny,...}.pt)."""
    m = re.match(r"(sam2(?:\.1)?)_hiera_(tiny|small|base_plus|large)", checkpoint.name)
    if not m:
        raise ValueError(f"{checkpoint}: cannot tell its SAM 2 model config from the name; pass it "
                         "(e.g. configs/sam2.1/sam2.1_hiera_t.yaml)")
    return f"configs/{m[1]}/{m[1]}_hiera_{_CONFIG_SIZES[m[2]]}.yaml"


class SAM2Segmenter:
    def __init__(self, checkpoint: str | Path, config: str | None = None, overrides: tuple[str, ...] = ()):
        """overrides: Hydra overrides of the model config (the tests shrink the model with them)."""
        import torch

        checkpoint = Path(checkpoint)
        if checkpoint.is_dir():  # the folder `hoi models pull` made: its one checkpoint
            found = sorted(checkpoint.glob("sam2*.pt"))
            if len(found) != 1:
                raise ValueError(f"{checkpoint}: a folder holding {len(found)} SAM 2 checkpoints (sam2*.pt); "
                                 + ("name one of them" if found else "see `hoi models pull sam2.1-hiera-tiny DIR`"))
            checkpoint = found[0]
        if not checkpoint.is_file():
            raise ValueError(f"{checkpoint}: no SAM 2 checkpoint there; weights are not downloaded at run time "
                             "(see `hoi models pull sam2.1-hiera-tiny DIR`)")
        config = config or config_for(checkpoint)
        try:
            from sam2.build_sam import build_sam2_video_predictor
        except Exception as e:
            raise ValueError(f"SAM 2 segmentation needs the sam2 package: pip install 'hoi-amodal[sam2]' "
                             f"({type(e).__name__}: {e})") from None
        self.device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
        try:
            self.predictor = build_sam2_video_predictor(config, str(checkpoint), device=self.device,
                                                        hydra_overrides_extra=list(overrides))
        except (RuntimeError, KeyError) as e:  # a state dict of another model, or no "model" entry
            raise ValueError(f"{checkpoint}: not a checkpoint of {config} ({type(e).__name__}: {e})") from None
        self.name = f"sam2:{checkpoint.name}"

    def segment(self, jpeg_dir: Path, n_frames: int, frame: int, prompts: dict[str, Prompt],
                on_frame: Callable[[int, np.ndarray, np.ndarray], None]) -> None:
        """Masks (target visible, occluder) of every frame of a folder 00000.jpg ..., from prompts on `frame`."""
        import torch

        autocast = (torch.autocast("cuda", dtype=torch.bfloat16) if self.device.type == "cuda"
                    else torch.autocast("cpu", enabled=False))
        with torch.inference_mode(), autocast:
            state = self.predictor.init_state(str(jpeg_dir), offload_video_to_cpu=True)
            for obj_id, role in enumerate(ROLES, start=1):
                p = prompts[role]
                pts = p.points + p.negative
                kw = {"box": np.array(p.box, np.float32)} if p.box is not None else {}
                if pts:
                    kw["points"] = np.array(pts, np.float32)
                    kw["labels"] = np.array([1] * len(p.points) + [0] * len(p.negative), np.int32)
                self.predictor.add_new_points_or_box(state, frame_idx=frame, obj_id=obj_id, **kw)
            seen = set()
            for reverse in (False, True):
                if reverse and frame == 0:
                    break
                for t, obj_ids, logits in self.predictor.propagate_in_video(state, start_frame_idx=frame,
                                                                            reverse=reverse):
                    if t in seen:
                        continue
                    seen.add(t)
                    masks = {i: (logits[k, 0] > 0).cpu().numpy() for k, i in enumerate(obj_ids)}
                    occluder = masks[2]
                    on_frame(t, masks[1] & ~occluder, occluder)
        if len(seen) != n_frames:
            raise RuntimeError(f"SAM 2 returned masks for {len(seen)} of {n_frames} frames")


def check_request(root: str | Path, frame: int, prompts: dict[str, Prompt], force: bool = False):
    """The sequence at root, once the prompts fit it (before any model is loaded)."""
    seq = load_sequence(root, masks=False)
    masks_dir = seq.root / "masks"
    if not force and any((masks_dir / r).exists() for r in ROLES):
        raise InputError(f"{masks_dir}: masks exist already; pass --force to replace them")
    if not 0 <= frame < seq.n_frames:
        raise InputError(f"prompt frame {frame}: the sequence has frames 0..{seq.n_frames - 1}")
    for role in ROLES:
        prompts[role].check(role, seq.width, seq.height)
    return seq


def segment_sequence(root: str | Path, segmenter: SAM2Segmenter, frame: int, prompts: dict[str, Prompt],
                     force: bool = False, progress: bool = True) -> Path:
    """Write masks/target and masks/occluder of the sequence at root (frames/ or video.mp4, and meta.json).
    Existing masks are kept unless force; the new ones appear whole or not at all."""
    from ..progress import bar as progress_bar

    seq = check_request(root, frame, prompts, force)
    root, masks_dir = seq.root, seq.root / "masks"
    names = ([f.name for f in seq.frame_files] if seq.frame_files else [frame_name(t) for t in range(seq.n_frames)])
    names = [Path(n).stem + ".png" for n in names]  # a mask is a PNG whatever its frame is (00000.jpg: 00000.png)
    with tempfile.TemporaryDirectory(prefix="hoi-segment-", dir=root) as tmp:
        tmp = Path(tmp)
        jpegs = tmp / "jpeg"
        jpegs.mkdir()
        for t in progress_bar(range(seq.n_frames), desc="frames to JPEG", disable=not progress):
            cv2.imwrite(str(jpegs / f"{t:05d}.jpg"), cv2.cvtColor(seq.frame(t), cv2.COLOR_RGB2BGR),
                        [cv2.IMWRITE_JPEG_QUALITY, 95])
        staged = tmp / "masks"
        for role in ROLES:
            (staged / role).mkdir(parents=True)
        bar = progress_bar(total=seq.n_frames, desc="SAM 2", disable=not progress)

        def write(t, target, occluder):
            for role, m in zip(ROLES, (target, occluder)):
                (staged / role / names[t]).write_bytes(encode_png(m))
            bar.update()

        segmenter.segment(jpegs, seq.n_frames, frame, prompts, write)
        bar.close()
        masks_dir.mkdir(exist_ok=True)
        for role in ROLES:
            if (masks_dir / role).exists():
                shutil.rmtree(masks_dir / role)
            (staged / role).rename(masks_dir / role)
    return masks_dir
