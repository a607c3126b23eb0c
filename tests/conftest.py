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
