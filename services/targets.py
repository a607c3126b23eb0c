"""Several targets in one job, as the service stores them.

A job's input/sequence.json is contract.describe_sequence of its one target, as before; with several targets it
holds the frames and sizes once and the description of each target under "targets" (each a whole description, so
that contract.open_described opens each target as the Sequence `hoi run` makes of it). The stages run every target
over the same chunks: the flow stage computes each pair's flow once for all of them, and the memory, masking and
inpainting stages hand on each target's results under the target's own name (work/masks/<name>/0003.npz).
"""
from __future__ import annotations

from hoi.contract import Sequence, camera_file, describe_sequence


def describe_job(seqs: list[Sequence], name: str | None = None) -> dict:
    """sequence.json of a job whose targets are `seqs` (one: describe_sequence of it). `name`: the sequence's name
    when the upload gives it (each target's is NAME/<target>, as contract.load_sequence names it)."""
    per = [describe_sequence(s) for s in seqs]
    if seqs[0].target is None:
        if name is not None:
            per[0]["name"] = name
        return per[0]
    base = name if name is not None else per[0]["name"].rsplit("/", 1)[0]
    for d in per:
        d["name"] = f"{base}/{d['target_name']}"
    first = per[0]
    return {"name": base, "n_frames": first["n_frames"], "height": first["height"], "width": first["width"],
            "prompt": None, "fps": first["fps"], "camera": any(d["camera"] for d in per), "frames": first["frames"],
            "target": None, "occluder": None, "points": None, "targets": per}


def target_descs(desc: dict) -> list[dict]:
    """The description of each target of a job (the job's own, with one)."""
    return desc.get("targets") or [desc]


def keyed(kind: str, target: str | None) -> str:
    """A hand-off's kind for one target: 'masks' with one target, 'masks/<name>' with several."""
    return kind if target is None else f"{kind}/{target}"


def job_files(desc: dict) -> list[str]:
    """The job-wide input files (not packed by frame): meta.json, each target's camera and its body.npz."""
    return (["meta.json"] + [camera_file(d.get("target_name")) for d in target_descs(desc) if d["camera"]]
            + [d["body"] for d in target_descs(desc) if d.get("body")])


def frame_files(desc: dict, t: int) -> list[str]:
    """The input files of frame t: the frame, and each target's masks and point cloud."""
    names = [desc["frames"][t]]
    for d in target_descs(desc):
        names += [d[kind][t] for kind in ("target", "occluder", "points") if d[kind]]
    return names


def job_targets(desc: dict) -> list[dict] | None:
    """What the job record and manifest list of the targets: None for the single-target layout."""
    if "targets" not in desc:
        return None
    return [{"name": d["target_name"], "prompt": d["prompt"], "kind": d["kind"]} for d in desc["targets"]]
