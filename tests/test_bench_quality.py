"""The quality benchmark harness on procedural clips (no shared data): gt row, Kin row, outputs."""

from __future__ import annotations

import csv

import numpy as np
import pytest

from physhmr.sim import procedural
from physhmr.training import bench_quality as B
from physhmr.training.synthetic import Noise


@pytest.fixture(scope="module")
def result(tmp_path_factory):
    clips = [("walk", procedural.walk(100 / 30.0).slice(0, 100)), ("wave", procedural.wave(100 / 30.0).slice(0, 100))]
    ctx = B.Context(30.0, None, None)
    rows, ms = B.run_synthetic(clips, ["kin-ik"], ctx, camera_seed=7, noise=Noise(enabled=False))
    out = tmp_path_factory.mktemp("bq")
    summary = B.summarise(rows)
    B.write_outputs(summary, rows, out, "test")
    return rows, summary, out, clips


def test_gt_row_is_zero_with_the_mocaps_own_feet(result):
    rows, summary, _, clips = result
    from physhmr.sim import metrics as M

    gt = [r for r in rows if r["method"] == "gt"]
    for r, (_, clip) in zip(gt, clips):
        for k in ("pa_mpjpe", "wa_mpjpe", "mpjpe", "acc", "vel"):
            assert r[k] == pytest.approx(0.0, abs=1e-6)
        feet = clip.body_pos[:, list(M.FOOT_JOINTS)]
        assert r["hv"] == pytest.approx(M.foot_height_variance(feet))
        assert r["fs"] == pytest.approx(M.foot_sliding(feet, M.contact_mask(feet)))
    assert summary[0]["method"] == "gt" and summary[0]["sr_pa100"] == 100.0


def test_kin_row_is_plausible_on_exact_keypoints(result):
    rows, summary, _, _ = result
    kin = next(s for s in summary if s["method"] == "kin-ik")
    assert kin["sr_pa100"] == 100.0
    assert 0 < kin["pa_mpjpe_own"] < 60.0  # mm, exact keypoints (60° FOV guess vs the true one)
    assert np.isfinite(kin["fs_own"]) and np.isfinite(kin["hv_own"])


def test_outputs_written(result):
    _, summary, out, _ = result
    for f in ("table.md", "table.csv", "chart.png", "per_clip.csv"):
        assert (out / f).is_file() and (out / f).stat().st_size > 0
    with open(out / "table.csv") as fh:
        assert [r["method"] for r in csv.DictReader(fh)] == ["gt", "kin-ik"]
    assert "| kin-ik |" in (out / "table.md").read_text()


def test_tick_semantics_hold_drops_and_delay():
    per = [np.full((2, 3), t, float) for t in range(6)]
    received = np.array([True, True, False, True, True, True])
    per[2] = None
    out = B._tick_output(per, received, delay=1)
    assert out[:, 0, 0].tolist() == [0, 0, 1, 1, 3, 4]


def test_cli_registered():
    from physhmr.runtime.cli import build_parser

    p = build_parser()
    a = p.parse_args(["bench", "quality", "--max-clips", "2"])
    assert a.func is B._run_cli and a.max_clips == 2


def test_tune_kin_never_makes_the_objective_worse(monkeypatch):
    from physhmr.runtime.kin import KinConfig
    from physhmr.training import tune_kin

    monkeypatch.setattr(tune_kin, "GRID", {"pos_accel_std": [0.75, 50.0], "floor_weight": [0.0, 1.0]})
    clip = procedural.walk(60 / 30.0).slice(0, 60)
    cfg, start, best = tune_kin.tune([clip], KinConfig(pos_accel_std=50.0), sweeps=1, say=lambda *_: None)
    assert best <= start
    assert cfg.pos_accel_std in (0.75, 50.0) and cfg.floor_weight in (0.0, 1.0, KinConfig().floor_weight)


def test_wilson_interval_brackets_the_rate():
    lo, hi = B.wilson_interval(14, 16)
    assert 60.0 < lo < 87.5 < hi < 98.0  # 14 of 16: the SR target of 90 % is inside the interval
    assert B.wilson_interval(0, 10)[0] == 0.0 and B.wilson_interval(10, 10)[1] == 100.0
    a, b = B.wilson_interval(140, 160)
    assert b - a < hi - lo  # ten times the trials: a narrower interval
    assert all(np.isnan(B.wilson_interval(0, 0)))


def test_several_camera_seeds_pool_one_run_per_clip_and_seed(tmp_path):
    clips = [("walk", procedural.walk(60 / 30.0).slice(0, 60))]
    ctx = B.Context(30.0, None, None)
    rows, _ = B.run_synthetic(clips, ["kin-ik"], ctx, camera_seed=[7, 8], noise=Noise())
    kin = [r for r in rows if r["method"] == "kin-ik"]
    assert [r["clip"] for r in kin] == ["walk#7", "walk#8"]
    assert kin[0]["mpjpe"] != kin[1]["mpjpe"]  # another camera and detector noise per seed
    one, _ = B.run_synthetic(clips, ["kin-ik"], ctx, camera_seed=8, noise=Noise())
    assert next(r for r in one if r["method"] == "kin-ik")["mpjpe"] == pytest.approx(kin[1]["mpjpe"])
    s = next(r for r in B.summarise(rows) if r["method"] == "kin-ik")
    assert s["clips"] == 2 and s["sr_pa100_lo"] <= s["sr_pa100"] <= s["sr_pa100_hi"]
    assert s["mpjpe_all_se"] == pytest.approx(abs(kin[0]["mpjpe"] - kin[1]["mpjpe"]) / 2)
    B.write_outputs(B.summarise(rows), rows, tmp_path, "two seeds")
    assert "Wilson" in (tmp_path / "table.md").read_text()


def test_harness_sim_uses_the_runtimes_early_fall_test():
    from types import SimpleNamespace

    from physhmr.sim import skeleton as sk
    from physhmr.training.bench_policies import _Sim

    stand = procedural.stand(0.5)
    buckled = stand.hinges[0].copy()
    for name in ("L_Hip_x", "R_Hip_x", "L_Knee_x", "R_Knee_x"):
        buckled[sk.HINGE_NAMES.index(name)] = -1.5
    first = {}
    for drop in (0.3, 0.0):
        s = _Sim(fall_head_drop=drop)
        k0 = SimpleNamespace(root_pos=stand.root_pos[0], root_quat=stand.root_quat[0], hinges=stand.hinges[0],
                             timestamp=0.0)
        s.start(k0)
        for t in range(1, 90):
            k = SimpleNamespace(**{**k0.__dict__, "timestamp": t / 30.0})  # Kin: the person stands
            s.observe(k)
            s.step(buckled, k)  # the avatar's legs buckle
            if s.resets:
                first[drop] = t
                break
        assert s.resets == 1 and s.early == (1 if drop else 0)
    assert first[0.3] < first[0.0]  # caught on the way down, not once on the floor
