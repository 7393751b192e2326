"""v2a mode: the student bundle (encoder + policy) drives the avatar; no person -> teacher stands."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("physhmr.runtime.encoder", reason="needs the causal encoder wrapper (issue 5)")

from physhmr.runtime import recording as recmod  # noqa: E402
from physhmr.runtime.pipeline import Pipeline, PipelineConfig  # noqa: E402
from physhmr.runtime.recording import load_recording  # noqa: E402
from physhmr.sim import procedural  # noqa: E402

from _runtime_helpers import make_student_bundle, make_teacher_bundle, synthetic  # noqa: E402


def test_v2a_student_drives_the_avatar_and_never_sees_no_person(tmp_path):
    student = make_student_bundle(tmp_path / "student")
    teacher = make_teacher_bundle(tmp_path / "teacher")
    clip = procedural.wave(1.0)
    opened, _ = synthetic(clip)
    inner = opened.pose_stage
    calls = []

    class Occluded:
        def process(self, frame):
            r = inner.process(frame)
            if 10 <= frame.source_index < 20:
                r.found = False
                r.confidence[:] = 0
            return r

    opened.pose_stage = Occluded()
    p = Pipeline(opened, PipelineConfig(mode="auto", policy=str(student), teacher=str(teacher),
                                        record=str(tmp_path / "r.npz"), progress=False))
    assert p.mode == "v2a"
    real = p.student.targets

    def spy(fields):
        calls.append(p._tick_index)
        assert fields["ray_conf"].max() > 0  # zeros are never fed to the student
        return real(fields)

    p.student.targets = spy
    s = p.run()
    rec = load_recording(tmp_path / "r.npz")
    assert s.ticks == clip.num_frames and s.nan_skipped == 0
    assert not any(10 <= t < 20 for t in calls) and len(calls) >= 15
    assert (rec["mode"][14:20] == recmod.MODE_CODES["standing"]).all()
    assert (rec["mode"][:10] == recmod.MODE_CODES["v2a"]).all()
    assert np.isfinite(rec["qpos"]).all()
