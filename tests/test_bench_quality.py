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
    assert a.func is B._run_cli and a.max_clips == 2 and a.placement == "kin"
    assert p.parse_args(["bench", "quality", "--placement", "truth"]).placement == "truth"
    assert not a.exact_keypoints and p.parse_args(["bench", "quality", "--exact-keypoints"]).exact_keypoints
    assert set(B.PHYSICS_METHODS) <= set(B.METHODS)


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


def test_camera_by_window_makes_a_windows_run_independent_of_the_selection():
    walk = ("walk@0", procedural.walk(60 / 30.0).slice(0, 60))
    wave = ("wave@0", procedural.wave(60 / 30.0).slice(0, 60))
    ctx = B.Context(30.0, None, None)

    def kin(rows, name):
        return next(r["mpjpe"] for r in rows if r["method"] == "kin-ik" and r["clip"] == name)

    alone, _ = B.run_synthetic([walk], ["kin-ik"], ctx, camera_seed=7, noise=Noise(), camera_by_window=True)
    second, _ = B.run_synthetic([wave, walk], ["kin-ik"], ctx, camera_seed=7, noise=Noise(), camera_by_window=True)
    assert kin(second, "walk@0") == pytest.approx(kin(alone, "walk@0"), rel=0, abs=1e-9)
    by_index, _ = B.run_synthetic([wave, walk], ["kin-ik"], ctx, camera_seed=7, noise=Noise())
    assert kin(by_index, "walk@0") != pytest.approx(kin(alone, "walk@0"), rel=0, abs=1e-9)  # the index's draw differs
    assert B.window_seed("walk@0") == B.window_seed("walk@0") != B.window_seed("walk@100")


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
        assert s.fall_ticks == [(t, t)]  # t ticks stepped, placed at the start (tick 0)
        for u in range(1, 90):  # the reset placed it again: the next fall counts from there
            k = SimpleNamespace(**{**k0.__dict__, "timestamp": (t + u) / 30.0})
            s.observe(k)
            s.step(buckled, k)
            if s.resets == 2:
                break
        assert s.fall_ticks[1] == (t + u, u)
    assert first[0.3] < first[0.0]  # caught on the way down, not once on the floor


def test_truth_placement_puts_the_avatar_in_the_clips_true_state():
    """``--placement truth``: the start, the moving start and a fall reset happen when Kin's estimates decide, but
    each puts the avatar in the clip's true state of that tick (pose and velocities); "kin" keeps Kin's."""
    from types import SimpleNamespace

    from physhmr.runtime.pipeline import PipelineConfig
    from physhmr.sim import skeleton as sk
    from physhmr.sim.rotations import quat_rotate_inv
    from physhmr.training import bench_policies as BP

    walk = procedural.walk(3.0)
    cfg = PipelineConfig()
    ctx = SimpleNamespace(reset_velocity=cfg.reset_velocity, reset_balance_speed=cfg.reset_balance_speed,
                          start_velocity=cfg.start_velocity, fall_head_drop=cfg.fall_head_drop, placement="truth")
    with pytest.raises(ValueError, match="clip"):
        BP._sim_for(ctx)
    with pytest.raises(ValueError, match="placement"):
        BP._sim_for(SimpleNamespace(placement="oracle"), walk)
    assert BP._sim_for(SimpleNamespace(**{**ctx.__dict__, "placement": "kin"}), walk).truth is None
    s = BP._sim_for(ctx, walk)
    lag = 5  # Kin: the walk 5 frames late, 2 cm off, the pose a little bent
    def kin(t):
        j = max(t - lag, 0)
        return SimpleNamespace(root_pos=walk.root_pos[j] + [0.02, 0.0, 0.0], root_quat=walk.root_quat[j],
                               hinges=walk.hinges[j] * 0.9, timestamp=j / 30.0)

    def assert_true_state(j):
        sim = s.sim
        np.testing.assert_allclose(sim.hinge_pos[0], np.clip(walk.hinges[j], *sk.HINGE_LIMITS.T), atol=1e-9)
        np.testing.assert_allclose(sim.hinge_vel[0], walk.dof_vel[j], atol=1e-9)
        np.testing.assert_allclose(sim.root_pos[0, :2], walk.root_pos[j, :2], atol=1e-9)  # lifted, not moved
        np.testing.assert_allclose(sim.qvel[0, :3], walk.body_vel[j, 0], atol=1e-9)
        np.testing.assert_allclose(sim.qvel[0, 3:6], quat_rotate_inv(walk.root_quat[j], walk.body_angvel[j, 0]),
                                   atol=1e-9)

    s.start(kin(0))
    assert_true_state(0)
    for t in range(60):  # the moving start comes when Kin's window says so, in the true state of its tick
        s.observe(kin(t))
        if s.starts:
            assert_true_state(t)
            break
        s.step(s.sim.hinge_pos[0].copy(), kin(t))
    assert s.starts == 1 and t > 5
    s.reset_to(kin(s.tick), moving=True)  # a fall reset: the true state of the tick the step ended in
    assert_true_state(s.tick)


def test_fall_timing_columns_and_their_summary(result, tmp_path):
    rows = [dict(r) for r in result[0]]
    kin = [r for r in rows if r["method"] == "kin-ik"]
    assert all(np.isnan(r["first_fall_tick"]) and np.isnan(r["fall_after_placement"]) for r in rows)
    s = next(x for x in B.summarise(rows) if x["method"] == "kin-ik")
    assert np.isnan(s["first_fall_tick"]) and np.isnan(s["fall_after_placement"])
    kin[0].update(resets=2, first_fall_tick=30.0, fall_after_placement=25.0)
    kin[1].update(resets=1, first_fall_tick=50.0, fall_after_placement=41.0)
    s = next(x for x in B.summarise(rows) if x["method"] == "kin-ik")
    assert s["first_fall_tick"] == 40.0 and s["fall_after_placement"] == 33.0 and s["fell_pct"] == 100.0
    B.write_outputs(B.summarise(rows), rows, tmp_path, "falls")
    assert "| kin-ik | 3 | 0 | 100.0 | 40 | 33 |" in (tmp_path / "table.md").read_text()


def _per_clip(path, method, values):
    """A per_clip.csv with one ``method`` row per clip: values = [(clip, mpjpe, resets)]."""
    keys = ["clip", "method", "pa_mpjpe", "mpjpe", "fs", "hv", "success_pa100", "resets"]
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys)
        w.writeheader()
        for clip, mp, resets in values:
            w.writerow({"clip": clip, "method": "gt", "pa_mpjpe": 0.0, "mpjpe": 0.0, "fs": 1.0, "hv": 0.1,
                        "success_pa100": True, "resets": 0})
            w.writerow({"clip": clip, "method": method, "pa_mpjpe": mp / 2, "mpjpe": mp, "fs": 10.0, "hv": 5.0,
                        "success_pa100": mp < 200, "resets": resets})


def test_compare_pairs_runs_by_clip_and_reports_the_paired_error(tmp_path, capsys):
    rng = np.random.default_rng(3)
    clips = [f"walk_{i:02d}@0#{s}" for i in range(20) for s in (1, 2)]
    base = 100 + 40 * rng.standard_normal(len(clips))  # the runs' own spread ...
    delta = -5 + rng.standard_normal(len(clips))  # ... far larger than B's gain
    _per_clip(tmp_path / "a.csv", "v2a", [(c, m, int(m > 120)) for c, m in zip(clips, base)])
    # B's file lists the clips in another order: pairing is by clip, not by row
    _per_clip(tmp_path / "b.csv", "track", [(c, m, 0) for c, m in reversed(list(zip(clips, base + delta)))])
    res = B.paired_compare(B.read_per_clip(tmp_path / "a.csv"), B.read_per_clip(tmp_path / "b.csv"), "v2a", "track")
    m = res["metrics"]["mpjpe"]
    assert res["runs"] == len(clips) and m["n"] == len(clips)
    assert m["diff"] == pytest.approx(delta.mean()) and m["se"] == pytest.approx(delta.std(ddof=1) / np.sqrt(len(clips)))
    assert m["a"] == pytest.approx(base.mean()) and m["b"] == pytest.approx((base + delta).mean())
    assert res["metrics"]["pa_mpjpe"]["diff"] == pytest.approx(delta.mean() / 2)
    assert res["fell_pct_a"] == pytest.approx(100 * np.mean(base > 120)) and res["fell_pct_b"] == 0.0
    assert res["b_better"] == int((delta < 0).sum())
    # through the CLI: the table and the numbers beside it
    from physhmr.runtime.cli import build_parser

    a = build_parser().parse_args(["bench", "compare", str(tmp_path / "a.csv"), str(tmp_path / "b.csv"),
                                   "--method-b", "track", "--out", str(tmp_path / "cmp.md")])
    assert a.func(a) == 0
    assert f"{delta.mean():+.2f} ± {delta.std(ddof=1) / np.sqrt(len(clips)):.2f}" in capsys.readouterr().out
    assert (tmp_path / "cmp.md").is_file() and (tmp_path / "cmp.json").is_file()


def test_compare_refuses_runs_of_different_clips_and_bad_files(tmp_path):
    _per_clip(tmp_path / "a.csv", "v2a", [("walk_a", 90.0, 0), ("walk_b", 80.0, 1)])
    _per_clip(tmp_path / "b.csv", "v2a", [("walk_a", 90.0, 0), ("walk_c", 80.0, 1)])
    ra, rb = B.read_per_clip(tmp_path / "a.csv"), B.read_per_clip(tmp_path / "b.csv")
    with pytest.raises(ValueError, match="different clips.*1 only in A.*walk_b.*--camera-seed"):
        B.paired_compare(ra, rb)
    with pytest.raises(ValueError, match="no rows of method 'kin'.*'gt', 'v2a'"):
        B.paired_compare(ra, ra, method_b="kin")
    with pytest.raises(FileNotFoundError, match="no per_clip.csv"):
        B.read_per_clip(tmp_path / "missing")
    (tmp_path / "bad.csv").write_text("clip,method,mpjpe\nwalk_a,v2a,lots\n")
    with pytest.raises(ValueError, match=r"bad.csv: row 2, column 'mpjpe': 'lots' is not a number"):
        B.read_per_clip(tmp_path / "bad.csv")


def test_styles_split_runs_into_trained_and_unseen_styles(tmp_path, capsys):
    """`bench styles`: a style no train clip has is "unseen"; ratios and changes against the kin / track rows
    on the same runs; a clip the library lacks or a method given twice is refused by name."""
    from dataclasses import replace

    from physhmr.sim.motion import MotionLibrary, library_meta
    from physhmr.sim.procedural import random_motion

    names = ["d_walk_calm_001", "d_walk_calm_002", "d_walk_odd_001"]  # "odd" only in the test split
    clips = [replace(random_motion(seed=i, duration=0.5, name=n), meta={"style": n.split("_")[2]})
             for i, n in enumerate(names)]
    lib = MotionLibrary(clips).save(tmp_path / "lib.npz")
    assert [m["style"] for _, m in library_meta(lib)] == ["calm", "calm", "odd"]
    (tmp_path / "split.txt").write_text("d_walk_calm_002\nd_walk_odd_001\n")
    styles, train = B.clip_styles(lib, tmp_path / "split.txt")
    assert train == {"calm"} and styles["d_walk_odd_001"] == "odd"
    runs = [f"{n}@0#{s}" for n in names[1:] for s in (1, 2)]
    # kin 100 mm everywhere; v2a 90 on the calm runs, 200 on the odd ones, which also fall once each
    _per_clip(tmp_path / "kin.csv", "kin", [(c, 100.0, 0) for c in runs])
    _per_clip(tmp_path / "v2a.csv", "v2a", [(c, 90.0 if "calm" in c else 200.0, int("odd" in c)) for c in runs])
    rows = B.read_per_clip(tmp_path / "kin.csv") + B.read_per_clip(tmp_path / "v2a.csv")
    sr = {(r["group"], r["method"]): r for r in B.style_rows(rows, styles, train)}
    seen, unseen = sr[("styles trained on", "v2a")], sr[("unseen styles", "v2a")]
    assert seen["runs"] == 2 and seen["resets"] == 0 and seen["mpjpe_vs_kin"] == pytest.approx(0.9)
    assert unseen["resets"] == 2 and unseen["fell_pct"] == 100.0 and unseen["sr_pa100"] == 0.0
    assert unseen["mpjpe_vs_kin"] == pytest.approx(2.0) and unseen["fs_vs_kin_pct"] == pytest.approx(0.0)
    assert sr[("style odd", "v2a")]["mpjpe"] == 200.0 and "mpjpe_vs_kin" not in sr[("style odd", "kin")]
    assert "fs_vs_track_pct" not in seen  # no track row given
    with pytest.raises(ValueError, match="appears twice"):
        B.style_rows(rows + B.read_per_clip(tmp_path / "v2a.csv"), styles, train)
    _per_clip(tmp_path / "other.csv", "v2a", [("d_run_calm_009@0", 80.0, 0)])
    with pytest.raises(ValueError, match="1 clip.*not in the motion library.*d_run_calm_009.*--library"):
        B.style_rows(B.read_per_clip(tmp_path / "other.csv"), styles, train)
    from physhmr.runtime.cli import build_parser

    a = build_parser().parse_args(["bench", "styles", str(tmp_path / "kin.csv"), str(tmp_path / "v2a.csv"),
                                   "--library", str(lib), "--split-file", str(tmp_path / "split.txt"),
                                   "--out", str(tmp_path / "styles.md")])
    assert a.func(a) == 0
    out = capsys.readouterr().out
    assert "unseen in training: odd" in out and "| unseen styles | v2a | 2 | 2 | 100.0 | 0.0 | 200.0 | 2.00 |" in out
    assert (tmp_path / "styles.csv").read_text().startswith("group,method,runs")


def test_delay_ticks_change_only_the_streams_delay_and_a_later_view_costs_kin_accuracy():
    """`bench quality --delay-ticks`: the same cameras and detector noise at another observation delay (the
    delay is the stream's last draw), so runs pair across delays; a causal consumer gets no negative delay."""
    from physhmr.training.synthetic import delayed_noise, make_stream

    clip = procedural.walk(90 / 30.0).slice(0, 90)
    a, b = (make_stream(clip, np.random.default_rng(3), noise=delayed_noise(d)) for d in ((0, 0), (4, 4)))
    assert (a.delay, b.delay) == (0, 4)
    np.testing.assert_array_equal(a.landmarks_px, b.landmarks_px)
    np.testing.assert_array_equal(a.received, b.received)
    ctx = B.Context(30.0, None, None)
    err = {}
    for d in (0, 4):
        rows, _ = B.run_synthetic([("walk", clip)], ["kin-ik"], ctx, camera_seed=7, noise=delayed_noise((d, d)))
        err[d] = next(r for r in rows if r["method"] == "kin-ik")["mpjpe"]
    assert err[4] > err[0] + 5.0, err  # 4 ticks late on a walk: the pose shown is the one of 0.13 s before
    with pytest.raises(ValueError, match=r"--delay-ticks \['-1', '-1'\]: expected \[lo, hi\] with 0 <= lo"):
        delayed_noise(["-1", "-1"], "--delay-ticks", lo_min=0)
    with pytest.raises(ValueError, match="expected two integers"):
        delayed_noise(["x"], "--delay-ticks")
    from physhmr.runtime.cli import build_parser

    assert build_parser().parse_args(["bench", "quality", "--delay-ticks", "0,0"]).delay_ticks == "0,0"
