from pathlib import Path

import pytest
from hoi.synth.scene import synth_sequence

SHARED_DATA = Path(__file__).resolve().parents[2] / "shared" / "data"


@pytest.fixture
def digest():
    """sha256 over FrameResults' completed frames and masks, in order: whether two runs gave the same bytes."""
    import hashlib

    import numpy as np

    def of(results) -> str:
        h = hashlib.sha256()
        for r in results:
            for a in (r.completed, r.amodal, r.occlusion):
                h.update(np.ascontiguousarray(a).tobytes())
        return h.hexdigest()
    return of


@pytest.fixture(scope="session")
def tiny_seq(tmp_path_factory) -> Path:
    """A small procedural sequence with ground truth, made once per test session."""
    return synth_sequence(tmp_path_factory.mktemp("seq") / "tiny", frames=16, seed=3, size=(96, 128))


def video_clip(seq: Path, out: Path, frames: int) -> Path:
    """The video form of the data contract: the first `frames` frames of `seq` as out/video.mp4 (mp4v), their masks
    as out/masks/, and a meta.json. Returns out."""
    import shutil

    import cv2
    from hoi.contract import frame_name

    for kind in ("target", "occluder"):
        (out / "masks" / kind).mkdir(parents=True)
        for t in range(frames):
            shutil.copy(seq / "masks" / kind / frame_name(t), out / "masks" / kind)
    first = cv2.imread(str(seq / "frames" / frame_name(0)))
    vw = cv2.VideoWriter(str(out / "video.mp4"), cv2.VideoWriter_fourcc(*"mp4v"), 10, first.shape[1::-1])
    for t in range(frames):
        vw.write(cv2.imread(str(seq / "frames" / frame_name(t))))
    vw.release()
    (out / "meta.json").write_text('{"prompt": "a box"}')
    return out


def box_sequence(root: Path, occluder, visible=None, frames: int = 30, size: tuple[int, int] = (72, 112), top: int = 16,
                 seed: int = 0) -> Path:
    """A textured 40x48 box drifting right by a pixel a frame over a fixed background, at `root`: occluder(t, x0, y0)
    gives frame t's occluder mask (the box's corner at x0, y0), visible(amodal, occluder) its target mask (default:
    the box less the occluder, exact). With gt/amodal and gt/target_rgb, no points/: the shape must come from the
    masks."""
    import json

    import numpy as np
    from hoi.contract import encode_png, frame_name

    H, W = size
    rng = np.random.default_rng(seed)
    texture = (rng.uniform(0, 1, (40, 48, 3)) * 255).astype(np.uint8)
    background = (np.indices((H, W)).sum(0)[..., None] * np.array([1, 2, 3]) % 97 + 60).astype(np.uint8)
    for t in range(frames):
        x0, y0 = 20 + t, top
        frame = background.copy()
        frame[y0:y0 + 40, x0:x0 + 48] = texture
        amodal = np.zeros((H, W), bool)
        amodal[y0:y0 + 40, x0:x0 + 48] = True
        occ = occluder(t, x0, y0)
        composite = frame.copy()
        composite[occ] = (200, 170, 140)
        for path, img in ((root / "frames" / frame_name(t), composite),
                          (root / "masks" / "target" / frame_name(t),
                           amodal & ~occ if visible is None else visible(amodal, occ)),
                          (root / "masks" / "occluder" / frame_name(t), occ),
                          (root / "gt" / "amodal" / frame_name(t), amodal),
                          (root / "gt" / "target_rgb" / frame_name(t), frame)):
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_bytes(encode_png(img))
    (root / "meta.json").write_text(json.dumps({"prompt": "a box", "fps": 10}))
    return root
