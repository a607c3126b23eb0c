"""The memory stage's one task a job, on its own: it reports its progress and stops when its job ends, as every
other stage does at each frame."""
import pytest
from hoi.amodal.pipeline import PipelineConfig, pair_motions
from hoi.contract import load_sequence


class JobOf:
    """What the memory task asks of its chunk, for one job of one chunk, ended after `stop_after` questions."""

    def __init__(self, seq, stop_after: int | None):
        self.seq, self.stop_after, self.asked, self.reported, self.handed = seq, stop_after, 0, [], []
        self.job_id, self.desc, self.config = "j", {"n_frames": seq.n_frames}, PipelineConfig()
        self.job = {"n_chunks": 1}
        self.found = {}
        pair_motions(seq, self.config, range(seq.n_frames - 1), lambda k, f, b: self.found.__setitem__(k, (f, b)))

    def sequences(self, frames):
        return [self.seq]

    def motions(self, pairs, seq):
        return self.found.__getitem__

    def job_chunk(self, i):
        return range(self.seq.n_frames)

    def should_stop(self):
        self.asked += 1
        return self.stop_after is not None and self.asked > self.stop_after

    def progress(self, frames_done):
        self.reported.append(frames_done)

    def hand_on(self, kind, arrays, index=None):
        self.handed.append(kind)


def test_the_memory_stage_reports_each_frame_and_stops_when_its_job_ends(tiny_seq):
    from services.memory.tasks import work
    from services.worker import Cancelled

    seq = load_sequence(tiny_seq)
    T = seq.n_frames
    whole = JobOf(seq, None)
    frames, steps = work(whole)
    assert frames == T and steps["memory"] > 0
    assert whole.asked == 2 * T  # both passes, frame by frame
    assert whole.reported == sorted(whole.reported) and whole.reported[-1] == T
    assert len(set(whole.reported)) == T + 1  # 0 .. T: the bar moves while the memory is built, not at the end
    assert whole.handed == ["memory"]

    ended = JobOf(seq, T // 2)
    with pytest.raises(Cancelled):
        work(ended)
    assert ended.asked == T // 2 + 1 and ended.handed == []  # stopped at the next frame; nothing handed on
