"""Coverage and PSNR on the claimed hidden pixels: what a mask finds, apart from how well it is filled."""
import numpy as np
from hoi.contract import load_sequence
from hoi.eval.metrics import SequenceScorer


def test_coverage_and_claimed_psnr(tiny_seq):
    seq = load_sequence(tiny_seq)
    t = next(t for t in range(seq.n_frames) if (seq.gt_amodal(t) & seq.occluder_mask(t)).sum() > 20)
    hidden = seq.gt_amodal(t) & seq.occluder_mask(t)
    ys, xs = np.nonzero(hidden)
    half = hidden.copy()
    half[ys[: len(ys) // 2], xs[: len(ys) // 2]] = False  # claim only part of the hidden pixels
    out = np.zeros((seq.height, seq.width, 4), np.uint8)
    claimed = seq.target_mask(t) | half
    out[..., :3] = seq.gt_target_rgb(t) * claimed[..., None]  # exact where it claims, black elsewhere (as output)
    out[..., 3] = claimed * 255
    sc = SequenceScorer(seq)
    sc.add(t, out)
    r = sc.result()
    assert abs(r["coverage"] - 100 * half.sum() / hidden.sum()) < 1e-6
    assert r["psnr_claimed"] > 100  # exact where claimed
    assert r["psnr_hidden"] < 60  # but the unclaimed pixels count as black in the PSNR over all hidden pixels
