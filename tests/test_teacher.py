"""Teacher env, runner (checkpoint/resume), export parity, DDP, split hygiene."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from _clips import standing_wave_clip  # noqa: E402
from physhmr.sim import obs_spec  # noqa: E402
from physhmr.training.config import load_config  # noqa: E402
from physhmr.training.imitation_env import ImitationEnv  # noqa: E402
from physhmr.training.reference import ReferenceBank  # noqa: E402
from physhmr.training.runner import TeacherRunner  # noqa: E402

HERE = Path(__file__).parent


@pytest.fixture(scope="module")
def bank():
    return ReferenceBank.from_clips([standing_wave_clip(T=60), standing_wave_clip(T=45, name="w2", amp=0.3)])


def _cfg(tmp, **run):
    return load_config(overrides={"env": {"num_envs": 8}, "ppo": {"horizon": 8, "critic_warmup_iters": 1,
                                  "actor_hidden": [64, 32], "critic_hidden": [64, 32]},
                                  "run": {"out_dir": str(tmp), "total_steps": 10 ** 9, "seed_checkpoint": "", **run}})


def test_env_shapes_rsi_and_zero_residual_tracks(bank):
    cfg = _cfg("/tmp/unused")
    env = ImitationEnv(bank, cfg.env, cfg.reward, seed=0)
    obs = env.reset()
    assert obs.shape == (8, obs_spec.TEACHER.size) and obs.dtype == np.float32
    assert np.all(env.frame <= bank.lengths[env.clip] - 2)
    fails = 0
    for _ in range(30):
        obs, rew, done, info = env.step(np.zeros((8, 69)))
        assert np.all(np.isfinite(obs)) and rew.shape == (8,)
        assert set(info["terms"]) == {"pos", "rot", "vel", "angvel", "power"}
        fails += sum(e.failed for e in info["episodes"])
        assert np.all(info["time_outs"] <= done)
    assert fails == 0  # the PD feed-forward base alone tracks a standing wave


def test_an_exploded_env_earns_nothing_and_ends(bank):
    """A limb blown up under a slow root (sim.shadow.HINGE_BLOWUP_SPEED): reported as diverged, its reward
    terms zeroed (the logged terms are what PPO gets), its episode terminated; the others untouched."""
    from physhmr.sim import skeleton as sk
    from physhmr.sim.shadow import HINGE_BLOWUP_SPEED

    cfg = _cfg("/tmp/unused")
    env = ImitationEnv(bank, cfg.env, cfg.reward, seed=0)
    env.reset()
    hv = env.sim.hinge_vel
    hv[3, sk.HINGE_NAMES.index("L_Elbow_y")] = 4 * HINGE_BLOWUP_SPEED
    env.sim.reset([3], env.sim.root_pos[[3]], env.sim.root_quat[[3]], env.sim.hinge_pos[[3]], hinge_vel=hv[[3]])
    obs, rew, done, info = env.step(np.zeros((8, 69)))
    assert info["diverged"] == 1 and done[3] and info["terminated"][3] and rew[3] == 0.0
    assert all(v[3] == 0.0 for v in info["terms"].values())
    assert info["terms"]["pos"][np.arange(8) != 3].min() > 0 and not info["terminated"][np.arange(8) != 3].any()


def test_step_observes_reset_envs_only_and_matches_a_full_observation(bank):
    """After auto-resets a step recomputes only the reset envs' rows; the result equals observing every
    env afresh, and the terminal observation is the pre-reset one (equal elsewhere)."""
    cfg = _cfg("/tmp/unused")
    cfg.env.termination_distance = 0.05  # frequent resets
    env = ImitationEnv(bank, cfg.env, cfg.reward, seed=0)
    env.reset()
    rng = np.random.default_rng(0)
    resets = 0
    for _ in range(12):
        obs, rew, done, info = env.step(rng.normal(0, 1.0, (8, 69)))
        np.testing.assert_array_equal(obs, env.observe())
        np.testing.assert_array_equal(info["terminal_obs"][~done], obs[~done])
        if done.any():
            assert np.abs(info["terminal_obs"][done] - obs[done]).max() > 0
        resets += int(done.sum())
    assert resets > 0


def test_reference_noise_is_seen_not_rewarded(bank):
    from physhmr.training.rewards import imitation_terms

    import dataclasses

    cfg = _cfg("/tmp/unused")
    clean = ImitationEnv(bank, cfg.env, cfg.reward, seed=3)
    env_cfg = dataclasses.replace(cfg.env, ref_noise_share=1.0, ref_noise_root=0.2, ref_noise_body=0.02,
                                  ref_noise_hinge=0.1)
    noisy = ImitationEnv(bank, env_cfg, cfg.reward, seed=3)
    o_clean, o_noisy = clean.reset(), noisy.reset()
    # the same clips and frames (the noise has its own random stream), the same simulated state
    np.testing.assert_array_equal(clean.clip, noisy.clip)
    np.testing.assert_array_equal(clean.frame, noisy.frame)
    n_self = obs_spec.TEACHER.size - 576
    np.testing.assert_allclose(o_clean[:, :n_self], o_noisy[:, :n_self])
    assert np.abs(o_clean[:, n_self:] - o_noisy[:, n_self:]).max() > 1e-3  # the task obs sees the errors
    # observed reference = clean + the episode's horizontal offset + per-body jitter of the given size
    g = noisy.next_ref_index()
    d = noisy.observed_reference(g).body_pos - noisy.bank.state(g).body_pos
    off = d.mean(axis=1)
    np.testing.assert_allclose(off[:, :2], noisy.ref_offset[:, :2], atol=0.02)
    assert np.all(np.abs(noisy.ref_offset[:, 2]) == 0) and 0.05 < np.abs(noisy.ref_offset[:, :2]).mean() < 0.4
    assert 0.015 < (d - off[:, None]).std() < 0.025
    d2 = noisy.observed_reference(g).body_pos - noisy.bank.state(g).body_pos
    np.testing.assert_allclose(d2.mean(axis=1)[:, :2], off[:, :2], atol=0.02)  # the offset holds, the jitter is new
    assert not np.allclose(d, d2)
    # the residual base sees hinge errors of the given size
    assert 0.08 < (noisy.base_targets() - clean.base_targets()).std() < 0.12
    # the reward and termination use the clean reference
    _, _, _, info = noisy.step(np.zeros((8, 69)))
    g = noisy.bank.index(noisy.clip, noisy.frame)
    expect = imitation_terms(noisy.sim_state(), noisy.bank.state(g), noisy.sim.power(), noisy.reward_cfg)
    for k, v in info["terms"].items():
        np.testing.assert_allclose(v, expect[k])


def test_causal_reference_is_tracks_input_and_is_seen_not_rewarded(bank):
    """env.ref_causal_share: the policy sees the frame t - d extrapolated one tick -- the very BodyState and
    residual base the runtime's Track builds (runtime.stages.extrapolate + ReferenceState + TeacherPolicy's
    base) -- while the reward keeps the true reference; d is drawn per episode within ref_causal_delay."""
    import dataclasses

    from physhmr.runtime.stages import Pose, ReferenceState, extrapolate
    from physhmr.sim import skeleton as sk
    from physhmr.training.imitation_env import _FF
    from physhmr.training.rewards import imitation_terms

    cfg = _cfg("/tmp/unused")
    clean = ImitationEnv(bank, cfg.env, cfg.reward, seed=3)
    env = ImitationEnv(bank, dataclasses.replace(cfg.env, ref_causal_share=1.0, ref_causal_delay=[0, 2]),
                       cfg.reward, seed=3)
    clean.reset()
    obs = env.reset()
    np.testing.assert_array_equal(clean.clip, env.clip)  # its draws do not move the clip sampling
    assert env.ref_causal.all() and set(env.ref_delay) <= {0, 1, 2}
    env.ref_delay[:] = np.arange(8) % 3  # every delay present
    env.frame[0] = 0  # the clip's first frame: no velocity to extrapolate
    ref = env.observed_reference(env.next_ref_index())
    rs, b, dt = ReferenceState(), bank, 1.0 / 30.0
    for i in range(8):
        f = int(env.frame[i] - env.ref_delay[i])
        gc, gp = bank.index(env.clip[i], max(f, 0)), bank.index(env.clip[i], max(f - 1, 0))
        cur = Pose(b.body_pos[gc, 0], b.body_quat[gc, 0], b.hinges[gc])
        nxt = extrapolate(Pose(b.body_pos[gp, 0], b.body_quat[gp, 0], b.hinges[gp]), cur, 1.0)
        want = rs(cur, nxt, dt)
        np.testing.assert_allclose(ref.body_pos[i], want.body_pos[0], atol=1e-9)
        np.testing.assert_allclose(ref.body_vel[i], want.body_vel[0], atol=1e-9)
        base = nxt.hinges + _FF * (nxt.hinges - cur.hinges) / dt
        np.testing.assert_allclose(env.base_targets()[i], base, atol=1e-9)
        if f <= 0:  # at the first frame the extrapolation is the frame itself, at rest
            np.testing.assert_allclose(ref.body_vel[i], 0.0, atol=1e-9)
    true = bank.state(env.next_ref_index())
    late = env.ref_delay > 0
    assert np.abs(ref.body_pos[late] - true.body_pos[late]).max() > 1e-3  # an older frame is not t + 1
    # the reward (and termination) keep the true reference
    _, _, done, info = env.step(np.zeros((8, sk.NUM_HINGES)))
    g = env.bank.index(env.clip, env.frame)
    expect = imitation_terms(env.sim_state(), env.bank.state(g), env.sim.power(), env.reward_cfg)
    assert (~done).sum() >= 6  # (env 0, moved to frame 0 above, may have been reset)
    for k, v in info["terms"].items():
        np.testing.assert_allclose(v[~done], expect[k][~done])
    with pytest.raises(ValueError, match="ref_causal_delay"):
        ImitationEnv(bank, dataclasses.replace(cfg.env, ref_causal_share=1.0, ref_causal_delay=[2, 1]), cfg.reward)
    with pytest.raises(ValueError, match="ahead"):
        env.set_causal(np.arange(2), -1)


@pytest.mark.parametrize("name", ["teacher.toml", "teacher_causal.toml"])
def test_teacher_configs_load(name):
    cfg = load_config(str(HERE.parent / "configs" / name))
    if name == "teacher_causal.toml":  # the causal continuation: its own run folder and committed checkpoint
        assert cfg.env.ref_causal_share == 1.0 and list(cfg.env.ref_causal_delay) == [0, 2]
        assert cfg.run.out_dir == "runs/teacher_causal" and cfg.run.seed_checkpoint == "policies/teacher_causal/checkpoint.pt"
        assert cfg.env.num_envs == load_config(str(HERE.parent / "configs" / "teacher.toml")).env.num_envs


def test_early_termination_when_far_from_reference(bank):
    cfg = _cfg("/tmp/unused")
    env = ImitationEnv(bank, cfg.env, cfg.reward, seed=0)
    env.reset()
    env.sim.reset(None, [3.0, 0, 1.0], [1, 0, 0, 0], np.zeros(69))  # teleport 3 m away
    _, _, done, info = env.step(np.zeros((8, 69)))
    assert done.all() and not info["time_outs"].any()
    assert all(e.failed for e in info["episodes"])
    assert np.all(env.fail_ema > 0.5)  # hard-negative weights went up


def test_rest_starts_are_at_rest_lifted_and_wait_out_their_grace(bank):
    from physhmr.sim.shadow import RESET_LIFT, SITE_SOLE
    from physhmr.sim.skeleton import HINGE_LIMITS

    cfg = _cfg("/tmp/unused")
    cfg.env.rest_start, cfg.env.termination_distance = 1.0, 1e-4  # any step ends an episode ...
    env = ImitationEnv(bank, cfg.env, cfg.reward, seed=0)
    env.reset()
    g = bank.index(env.clip, env.frame)
    np.testing.assert_allclose(env.sim.hinge_pos, bank.hinges[g], atol=1e-9)  # the reference pose
    assert np.abs(env.sim.hinge_vel).max() == 0.0 and env.rest_starts == 8
    assert (env.sim.site_pos[:, :, 2].min(-1) >= RESET_LIFT + SITE_SOLE - 1e-6).all()
    _, _, done, _ = env.step(np.zeros((8, 69)))
    assert done.all()  # ... without a grace period
    cfg.env.rest_grace_steps = 5  # ... and only after 5 steps with one
    env = ImitationEnv(bank, cfg.env, cfg.reward, seed=0)
    env.reset()
    restarted = np.zeros(8, bool)  # episodes that reached their clip's end (a time-out) and began again
    for k in range(6):
        _, _, done, info = env.step(np.zeros((8, 69)))
        if k < 5:
            assert not info["terminated"].any()
            restarted |= done
    assert (~restarted).any() and info["terminated"][~restarted].all()
    env = ImitationEnv(bank, cfg.env, cfg.reward, seed=0)  # a fall ends the episode inside the grace
    env.reset()
    pos, quat, hinges = env.sim.root_pos.copy(), env.sim.root_quat.copy(), env.sim.hinge_pos.copy()
    pos[:4, 2] = 0.2  # lying on its side
    quat[:4] = [np.cos(np.pi / 4), np.sin(np.pi / 4), 0.0, 0.0]
    env.sim.reset(np.arange(4), pos[:4], quat[:4], hinges[:4])
    _, _, done, info = env.step(np.zeros((8, 69)))
    assert info["terminated"][:4].all() and not info["terminated"][4:].any()
    assert [e.rest for e in info["episodes"]] == [True] * 4  # logged as rest-start episodes
    from physhmr.training.runner import rollout_columns
    row = rollout_columns({}, 1, info["episodes"], 0.0, info["diverged"])
    assert row["episode/rest_count"] == 4 and row["episode/rest_failed"] == 1.0 and row["sim/diverged"] == 0
    cfg.env.rest_termination_distance = 1e3  # rest starts may trail by more after the grace
    env = ImitationEnv(bank, cfg.env, cfg.reward, seed=0)
    env.reset()
    for k in range(6):
        _, _, done, info = env.step(np.zeros((8, 69)))
        assert not info["terminated"].any()
    cfg.env.rest_termination_distance = 0.0
    cfg.env.rest_velocity = 1.0  # a random share of the reference's velocities
    env = ImitationEnv(bank, cfg.env, cfg.reward, seed=0)
    env.reset()
    g = bank.index(env.clip, env.frame)
    ratio = (env.sim.hinge_vel * bank.dof_vel[g]).sum(-1) / (bank.dof_vel[g] ** 2).sum(-1)
    assert (ratio > 0).all() and (ratio < 1).all() and ratio.std() > 0.05 and env.at_rest.all()
    np.testing.assert_allclose(env.sim.hinge_vel, ratio[:, None] * bank.dof_vel[g], atol=1e-9)
    cfg.env.rest_velocity = 0.0
    cfg.env.rest_noise, cfg.env.rest_root_noise = 0.1, 0.2  # Kin-like errors on the rest pose
    env = ImitationEnv(bank, cfg.env, cfg.reward, seed=0)
    env.reset()
    g = bank.index(env.clip, env.frame)
    err = env.sim.hinge_pos - bank.hinges[g]
    assert 0.05 < err.std() < 0.1 and np.abs(env.sim.hinge_vel).max() == 0.0
    assert (env.sim.hinge_pos >= HINGE_LIMITS[:, 0] - 1e-9).all() and (env.sim.hinge_pos <= HINGE_LIMITS[:, 1] + 1e-9).all()
    d = np.linalg.norm(env.sim.root_pos[:, :2] - bank.body_pos[g, 0, :2], axis=-1)
    assert 0.05 < d.mean() < 0.5
    cfg.env.rest_noise = cfg.env.rest_root_noise = 0.0
    cfg.env.rest_tilt, cfg.env.rest_root_noise = 0.08, 0.2  # a whole-body lean about the lowest point (moved by the noise)
    env = ImitationEnv(bank, cfg.env, cfg.reward, seed=0)
    env.reset()
    g = bank.index(env.clip, env.frame)
    from physhmr.sim.rotations import quat_angle, quat_conj, quat_mul, quat_to_axis_angle
    dq = quat_mul(env.sim.root_quat, quat_conj(bank.body_quat[g, 0]))  # the world-frame rotation applied
    assert 0.02 < np.median(quat_angle(dq)) < 0.2
    np.testing.assert_allclose(quat_to_axis_angle(dq)[:, 2], 0.0, atol=1e-9)  # about a horizontal axis: a tilt
    np.testing.assert_allclose(env.sim.hinge_pos, bank.hinges[g], atol=1e-9)  # the pose itself is kept
    cfg.env.rest_tilt = cfg.env.rest_root_noise = 0.0
    cfg.env.rest_start = 0.0  # RSI: the reference's velocities, no grace
    env = ImitationEnv(bank, cfg.env, cfg.reward, seed=0)
    env.reset()
    assert np.abs(env.sim.hinge_vel).max() > 0 and env.rest_starts == 0 and not env.grace.any()
    assert not env.at_rest.any()


def test_curriculum_success_leaves_rest_starts_out(bank, tmp_path):
    import csv

    cfg = _cfg(tmp_path, max_iters=3)
    cfg.env.rest_start, cfg.env.termination_distance = 1.0, 1e-4  # every episode a rest start that fails
    r = TeacherRunner(cfg, bank=bank, quiet=True)
    r.train()
    rows = list(csv.DictReader(open(r.log_path)))
    assert sum(int(x["episode/rest_count"]) for x in rows) > 0 and r.recent == []
    assert all(float(x["episode/rest_failed"]) == 1.0 for x in rows if int(x["episode/rest_count"]))
    # the failures steer the sampling, not the gate: its per-clip EMA counts tracking episodes only
    assert (r.env.fail_ema > 0.5).any() and (r.env.track_fail_ema == 0.5).all()
    assert all(float(x["curriculum/success"]) == 0.5 for x in rows)


def test_curriculum_gate_weighs_every_unlocked_clip_equally(bank, tmp_path):
    cfg = _cfg(tmp_path)
    env = ImitationEnv(bank, cfg.env, cfg.reward, seed=0)
    env.fail_ema[:] = env.track_fail_ema[:] = [0.9, 0.0]  # clip 0 fails, clip 1 is learned
    assert env.clip_weights()[0] > 0.9  # hard negatives: episodes as sampled would succeed ~10 %
    assert env.uniform_success() == pytest.approx(0.55)
    env.set_active_clips(np.array([1]))
    assert env.uniform_success() == pytest.approx(1.0)
    # tracking episodes that fail move the gate's EMA of their clip
    cfg.env.termination_distance = 1e-4
    env = ImitationEnv(bank, cfg.env, cfg.reward, seed=0)
    env.reset()
    ended = []
    for _ in range(3):
        ended += env.step(np.zeros((8, 69)))[3]["episodes"]
    assert ended and all(e.failed and not e.rest for e in ended)
    hit = sorted({e.clip for e in ended})
    assert (env.track_fail_ema[hit] > 0.5).all() and env.uniform_success() < 0.5
    np.testing.assert_array_equal(env.track_fail_ema, env.fail_ema)


def test_update_threads_only_during_the_update(bank, tmp_path):
    cfg = _cfg(tmp_path, max_iters=2)
    cfg.ppo.torch_threads, cfg.ppo.update_threads = 1, 2
    r = TeacherRunner(cfg, bank=bank, quiet=True)
    seen = []
    update = r.ppo.update

    def recording_update(*args, **kwargs):  # the real update, with the thread count it ran under noted
        seen.append(torch.get_num_threads())
        return update(*args, **kwargs)

    r.ppo.update = recording_update
    r.train()
    assert seen == [2, 2] and torch.get_num_threads() == 1


def test_runner_checkpoint_resume_and_export(bank, tmp_path):
    r = TeacherRunner(_cfg(tmp_path, max_iters=3), bank=bank, quiet=True)
    r.train()
    assert r.checkpoint_path.is_file() and r.log_path.is_file()
    lines = r.log_path.read_text().splitlines()
    assert len(lines) == 4 and "reward/pos" in lines[0] and "episode/success" in lines[0]
    w = [p.detach().clone() for p in r.model.parameters()]
    r2 = TeacherRunner(_cfg(tmp_path, max_iters=2), bank=bank, resume=True, quiet=True)
    assert r2.iteration == 3 and r2.steps == r.steps
    np.testing.assert_array_equal(r2.env.track_fail_ema, r.env.track_fail_ema)
    for a, b in zip(w, r2.model.parameters()):
        torch.testing.assert_close(a, b.detach())
    torch.testing.assert_close(r.model.obs_norm.mean, r2.model.obs_norm.mean)
    r2.train()
    assert r2.iteration == 5
    assert len(r2.log_path.read_text().splitlines()) == 6

    # a fresh clone resumes from the committed checkpoint (+ its log) when out_dir has none
    import shutil
    seed = tmp_path / "committed"
    seed.mkdir()
    shutil.copy2(r2.checkpoint_path, seed / "checkpoint.pt")
    shutil.copy2(r2.log_path, seed / "train_log.csv")
    r3 = TeacherRunner(_cfg(tmp_path / "fresh", seed_checkpoint=str(seed / "checkpoint.pt")), bank=bank,
                       resume=True, quiet=True)
    assert r3.iteration == 5 and len(r3.log_path.read_text().splitlines()) == 6

    # the exploration std is the config's, not the checkpoint's, on resume (a changed log_std takes effect)
    cfg4 = _cfg(tmp_path, max_iters=1)
    cfg4.ppo.log_std = -2.2
    r4 = TeacherRunner(cfg4, bank=bank, resume=True, quiet=True)
    assert r4.iteration == 5
    torch.testing.assert_close(r4.model.log_std, torch.full_like(r4.model.log_std, -2.2))
    for a, b in zip(r2.model.parameters(), r4.model.parameters()):
        torch.testing.assert_close(a.detach(), b.detach())

    # a checkpoint from before the gate's own EMA: the all-episode EMA stands in for it
    ck = torch.load(r2.checkpoint_path, weights_only=False)
    ck["fail_ema"] = np.array([0.3, 0.7])
    del ck["track_fail_ema"]
    old = tmp_path / "old" / "checkpoint.pt"
    old.parent.mkdir()
    torch.save(ck, old)
    r5 = TeacherRunner(_cfg(tmp_path / "old"), bank=bank, resume=True, quiet=True)
    np.testing.assert_array_equal(r5.env.track_fail_ema, [0.3, 0.7])
    np.testing.assert_array_equal(r5.env.fail_ema, [0.3, 0.7])

    from physhmr.policies.bundle import load_bundle
    from physhmr.training.export import export_teacher_bundle, onnx_parity
    folder = export_teacher_bundle(r2.model, tmp_path / "bundle", r2.cfg, r2.steps)
    assert onnx_parity(r2.model, folder / "policy.onnx", obs_spec.TEACHER.size) < 1e-4
    b = load_bundle(folder, kind="teacher")
    assert b.manifest["data"]["licence"] == "CC BY-NC 4.0"
    import onnx
    meta = {p.key: p.value for p in onnx.load(str(folder / "policy.onnx")).metadata_props}
    assert meta["physhmr/obs_spec_version"] == str(obs_spec.OBS_SPEC_VERSION)
    assert "L_Hip_x" in meta["physhmr/joint_names"]

    from physhmr.training.plots import plot_training_log
    png = plot_training_log(r2.log_path)
    assert png.stat().st_size > 10_000


def test_ddp_two_cpu_ranks_keep_identical_weights(tmp_path):
    import socket
    with socket.socket() as s:  # a free port: concurrent test runs must not collide
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=str(HERE))
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_port", str(port),
           str(HERE / "ddp_worker.py"), str(tmp_path)]
    res = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=480)
    assert res.returncode == 0, res.stderr[-3000:]
    a, b = (tmp_path / "rank0.sha").read_text(), (tmp_path / "rank1.sha").read_text()
    assert a == b


def test_training_clips_exclude_test_split(tmp_path):
    """The training manifest never contains a test-split clip (on a library the test makes)."""
    from physhmr.training.runner import load_training_clips
    motion = pytest.importorskip("physhmr.sim.motion")
    clips = []
    for name, content in [("dataset-1_walk_active_001", "walk"), ("dataset-1_walk_giant_001", "walk"),
                          ("dataset-2_wave-left-hand_elderly_006", "wave-left-hand")]:
        c = standing_wave_clip(T=10, name=name)
        clips.append(motion.MotionClip.from_hinges(name, 30.0, c.root_pos, c.root_quat, c.hinges,
                                                   meta={"content": content}))
    lib = motion.MotionLibrary(clips)
    lib.save(tmp_path / "lib.npz")
    split = tmp_path / "split.txt"
    split.write_text("dataset-1/dataset-1_walk_giant_001.bvh\ndataset-2/dataset-2_wave-left-hand_elderly_006.bvh\n")
    cfg = load_config(overrides={"run": {"library": str(tmp_path / "lib.npz"), "split_file": str(split)}})
    train, test = load_training_clips(cfg)
    names = {c.name for c in train}
    assert names == {"dataset-1_walk_active_001"}
    assert not names & set(test)
    # run.graft_arms: train walks with a train gesture's arms, never a test clip's, the same on every load
    clips.append(motion.MotionClip.from_hinges("dataset-2_wave-left-hand_elderly_001", 30.0, c.root_pos, c.root_quat,
                                               c.hinges + 0.1, meta={"content": "wave-left-hand"}))
    motion.MotionLibrary(clips).save(tmp_path / "lib.npz")
    cfg = load_config(overrides={"run": {"library": str(tmp_path / "lib.npz"), "split_file": str(split),
                                         "clip_filter": ["walk"], "graft_arms": 3}})
    train, _ = load_training_clips(cfg)
    grafts = [g for g in train if "+arms-" in g.name]
    assert [c.name for c in train][0] == "dataset-1_walk_active_001" and 1 <= len(grafts) <= 3
    assert all(g.name.startswith("dataset-1_walk_active_001+arms-dataset-2_wave-left-hand_elderly_001-") for g in grafts)
    assert [g.name for g in load_training_clips(cfg)[0] if "+arms-" in g.name] == [g.name for g in grafts]
    cfg.run.graft_donors = ["kick"]
    with pytest.raises(ValueError, match=r"graft 3 clips: no clips of the donor contents \['kick'\]"):
        load_training_clips(cfg)
    # run.mirror: the mirror image of each kept train clip (never of a test clip or a graft), grafts unchanged
    cfg.run.graft_donors = ["wave"]
    cfg.run.mirror = True
    mirrored = load_training_clips(cfg)[0]
    assert [c.name for c in mirrored if "mirror_of" in c.meta] == ["dataset-1_walk_active_001~mirror"]
    assert [g.name for g in mirrored if "+arms-" in g.name] == [g.name for g in grafts]
    assert len(mirrored) == len(train) + 1


def test_evaluate_full_clips_and_report(bank, tmp_path):
    from physhmr.training.config import EnvConfig
    from physhmr.training.evaluate import evaluate, rollout_clips, summarize, write_report
    cfg = EnvConfig()
    zero = lambda obs: np.zeros((obs.shape[0], 69), np.float32)  # noqa: E731
    res = evaluate(bank, zero, cfg, progress=False)
    assert [r.frames for r in res] == list(bank.lengths)
    assert all(r.success for r in res)  # the PD feed-forward base holds a standing wave
    assert all(0 < r.mpjpe_g < 100 for r in res)
    summ = write_report(res, tmp_path, "t")
    assert summ["all"]["SR"] == 1.0 and (tmp_path / "table.md").read_text().count("|") > 10
    # a policy that pushes every joint to its residual limit fails the clip (mean error > 0.5 m)
    wild = lambda obs: np.ones((obs.shape[0], 69), np.float32)  # noqa: E731
    bad = summarize(evaluate(bank, wild, EnvConfig(action_scale=1.0), progress=False))
    assert bad["all"]["SR"] < 1.0 and summ["all"]["fell"] == 0.0
    bent = summarize(evaluate(bank, wild, EnvConfig(action_scale=0.2), progress=False))  # folds up: falls
    assert bent["all"]["SR"] == 0.0 and bent["all"]["fell"] == 1.0
    (pos, qpos, fell), = rollout_clips(bank, zero, cfg, np.array([0]), progress=False).values()
    assert pos.shape == (bank.lengths[0], 24, 3) and qpos.shape == (bank.lengths[0], 76) and not fell.any()
    # recovery: from 1 s in, at the reference pose at rest, lifted like a reset; the clip runs from there
    (pos, qpos, fell), = rollout_clips(bank, zero, cfg, np.array([0]), progress=False, rest_at=1.0).values()
    assert len(pos) == bank.lengths[0] - 30
    g = bank.starts[0] + 30
    np.testing.assert_allclose(qpos[0, 7:], bank.hinges[g], atol=1e-9)
    assert qpos[0, 2] > bank.body_pos[g, 0, 2]  # lifted
    first = {}

    def seen(u):  # the policy's first observation from the rest start keeping u of the reference velocities
        def pol(obs):
            first.setdefault(u, obs.copy())
            return zero(obs)
        (_, q, _), = rollout_clips(bank, pol, cfg, np.array([0]), progress=False, rest_at=1.0, rest_velocity=u).values()
        return q

    np.testing.assert_allclose(seen(1.0)[0], seen(0.0)[0])  # the same start pose ...
    np.testing.assert_allclose(seen(0.0)[0], qpos[0])
    assert np.abs(first[1.0] - first[0.0]).max() > 1e-3  # ... moving (the self obs carries its velocities)
    rest = evaluate(bank, zero, cfg, progress=False, rest_at=1.0)
    assert [r.frames for r in rest] == [30] and all(r.success for r in rest)  # (45 - 30 frames: under 1 s)
    assert [r.frames for r in evaluate(bank, zero, cfg, progress=False, rest_at=0.5)] == [45, 30]
    assert [r.frames for r in evaluate(bank, zero, cfg, progress=False, rest_at=0.6)] == [42]  # 45 - 18 < 30
    # tilted starts: the pose at the rest start turned about a horizontal axis by the clip's own draw, every call alike
    from physhmr.sim.rotations import quat_angle, quat_conj, quat_mul, quat_to_axis_angle
    from physhmr.training.evaluate import start_tilt

    (_, qt, _), = rollout_clips(bank, zero, cfg, np.array([0]), progress=False, rest_at=1.0, rest_tilt=0.1).values()
    (_, qt2, _), = rollout_clips(bank, zero, cfg, np.array([0]), progress=False, rest_at=1.0, rest_tilt=0.1).values()
    np.testing.assert_array_equal(qt, qt2)
    dq = quat_mul(qt[0, 3:7], quat_conj(qpos[0, 3:7]))
    want = start_tilt(bank.names[0], 0.1)
    np.testing.assert_allclose(quat_to_axis_angle(dq), [want[0], want[1], 0.0], atol=1e-9)
    assert quat_angle(dq) > 0.01 and np.linalg.norm(start_tilt(bank.names[0], 0.2)) > np.linalg.norm(want)
    np.testing.assert_allclose(qt[0, 7:], qpos[0, 7:], atol=1e-9)  # the hinges untouched


def test_slow_rest_starts_are_tipped_over_their_feet(bank):
    import mujoco

    from physhmr.sim.shadow import RESET_LIFT, SITE_SOLE, SUPPORT_BAND

    def com_offsets(env):  # centre of mass to the mean of the feet on the floor (a lifted foot is no support)
        m, out = env.sim.model, []
        sides = [[m.body(n).id for n in side] for side in (("L_Ankle", "L_Toe"), ("R_Ankle", "R_Toe"))]
        for i in range(env.n):
            d = env.sim.get_data(i)
            mujoco.mj_comPos(m, d)
            low = [d.xpos[ids, 2].min() for ids in sides]
            feet = [j for ids, z in zip(sides, low) if z <= min(low) + SUPPORT_BAND for j in ids]
            out.append(np.linalg.norm(d.subtree_com[m.body("Pelvis").id][:2] - d.xpos[feet].mean(0)[:2]))
        return np.array(out)

    cfg = _cfg("/tmp/unused")
    cfg.env.rest_start, cfg.env.rest_noise = 1.0, 0.1  # Kin-like hinge errors: off balance
    offs = {}
    for gate in (0.0, 0.5):  # the standing waves' root is still: below a 0.5 m/s gate
        cfg.env.rest_balance_speed = gate
        env = ImitationEnv(bank, cfg.env, cfg.reward, seed=3)
        env.reset()
        offs[gate] = com_offsets(env)
        assert env.at_rest.all() and (env.sim.site_pos[:, :, 2].min(-1) >= RESET_LIFT + SITE_SOLE - 1e-6).all()
    assert offs[0.5].max() < 0.01 < offs[0.0].mean()


def test_tilted_about_lowest_keeps_the_support_point_and_tilts_by_the_angle():
    from physhmr.sim import procedural
    from physhmr.sim import skeleton as sk
    from physhmr.sim.motion import Kinematics
    from physhmr.sim.rotations import quat_angle, quat_conj, quat_mul
    from physhmr.training.imitation_env import tilted_about_lowest

    walk = procedural.walk(1.0)
    fk = Kinematics()
    idx = np.array([0, 10, 20])
    pos, quat, hinges = walk.root_pos[idx], walk.root_quat[idx], walk.hinges[idx]
    _, _, sites = fk(pos, quat, hinges)
    tilt = np.array([[0.1, 0.0], [0.0, -0.05], [0.03, 0.04]])
    p2, q2 = tilted_about_lowest(pos, quat, sites, tilt)
    _, _, s2 = fk(p2, q2, hinges)
    low = np.argmin(sites[:, :, 2], axis=1)
    np.testing.assert_allclose(s2[np.arange(3), low], sites[np.arange(3), low], atol=1e-9)  # the pivot stays
    np.testing.assert_allclose(quat_angle(quat_mul(q2, quat_conj(quat))), np.linalg.norm(tilt, axis=1), atol=1e-9)
    # tilting about x lifts the +y side: the head moves toward -y
    head = sk.SITE_NAMES.index("nose")
    assert s2[0, head, 1] < sites[0, head, 1] - 0.05


def test_graft_share_max_caps_the_grafted_clips_sampling_share():
    """``env.graft_share_max``: the grafted clips (their meta names a graft base) together get at most that
    share of the hard-negative sampling weight however often they fail; below the cap, and with the cap off,
    the weights are the failure EMAs plus the floor as before."""
    import dataclasses

    from physhmr.sim.motion import MotionClip, graft_arms

    def clip(name, amp):
        c = standing_wave_clip(T=40, name=name, amp=amp)
        return MotionClip.from_hinges(name, c.fps, c.root_pos, c.root_quat, c.hinges, {"content": "wave"})

    base, donor = clip("w_base", 0.5), clip("w_donor", 0.3)
    clips = [base, donor] + [graft_arms(base, donor, start=s) for s in (0, 5, 10)]
    b = ReferenceBank.from_clips(clips)
    np.testing.assert_array_equal(b.grafted, [False, False, True, True, True])
    cfg = _cfg("/tmp/unused")
    off = ImitationEnv(b, cfg.env, cfg.reward, seed=0)
    capped = ImitationEnv(b, dataclasses.replace(cfg.env, graft_share_max=0.25), cfg.reward, seed=0)
    for env in (off, capped):
        env.fail_ema[:] = [0.05, 0.05, 0.9, 0.9, 0.9]  # the grafts fail most: hard-negative mining favours them
    w_off, w_cap = off.clip_weights(), capped.clip_weights()
    assert w_off[2:].sum() > 0.8 and w_cap[2:].sum() == pytest.approx(0.25)
    np.testing.assert_allclose(w_cap[:2] / w_cap[0], w_off[:2] / w_off[0])  # within each group: as before
    np.testing.assert_allclose(w_cap[2:] / w_cap[2], w_off[2:] / w_off[2])
    clips_drawn, _ = capped._sample(20000)
    assert abs(np.isin(clips_drawn, [2, 3, 4]).mean() - 0.25) < 0.02
    for env in (off, capped):
        env.fail_ema[:] = [0.9, 0.9, 0.0, 0.0, 0.0]  # under the cap: untouched
    np.testing.assert_allclose(capped.clip_weights(), off.clip_weights())


def test_content_weight_multiplies_the_sampling_weight_by_content_prefix():
    """``env.content_weight``: each clip's hard-negative weight is multiplied by the weight of the longest content
    prefix it matches (1 for none), the draws follow, and a bad weight is refused naming its entry."""
    import dataclasses

    from physhmr.sim.motion import MotionClip
    from physhmr.training.imitation_env import content_multipliers

    def clip(name, content):
        c = standing_wave_clip(T=40, name=name, amp=0.3)
        return MotionClip.from_hinges(name, c.fps, c.root_pos, c.root_quat, c.hinges, {"content": content})

    b = ReferenceBank.from_clips([clip("a", "walk"), clip("b", "walk-back"), clip("c", "wave"), clip("d", "walk-back")])
    cfg = _cfg("/tmp/unused")
    weights = {"walk": 2.0, "walk-back": 5.0}
    np.testing.assert_allclose(content_multipliers(b, weights), [2.0, 5.0, 1.0, 5.0])
    plain = ImitationEnv(b, cfg.env, cfg.reward, seed=0)
    env = ImitationEnv(b, dataclasses.replace(cfg.env, content_weight=weights), cfg.reward, seed=0)
    for e in (plain, env):
        e.fail_ema[:] = [0.5, 0.1, 0.3, 0.7]
    w0, w = plain.clip_weights(), env.clip_weights()
    np.testing.assert_allclose(w / w[2], w0 / w0[2] * np.array([2.0, 5.0, 1.0, 5.0]))
    drawn, _ = env._sample(20000)
    np.testing.assert_allclose(np.bincount(drawn, minlength=4) / 20000, w, atol=0.015)
    for bad in (0.0, -1.0, float("nan"), "3"):
        with pytest.raises(ValueError, match="env.content_weight.walk-back"):
            content_multipliers(b, {"walk-back": bad})
    with pytest.raises(ValueError, match="env.content_weight: expected a table"):
        content_multipliers(b, 3.0)


CONFIGS = Path(__file__).resolve().parents[1] / "configs"


@pytest.mark.parametrize("path", sorted(CONFIGS.glob("teacher*.toml")), ids=lambda p: p.stem)
def test_teacher_configs_load(path):
    from physhmr.training.config import TeacherConfig

    cfg = load_config(path, cls=TeacherConfig)
    assert cfg.run.out_dir.startswith("runs/") and cfg.env.num_envs > 0
    if path.stem == "teacher_run":  # the graft teacher with the runs and dashes drawn 4 x: only that and its folder
        graft = load_config(CONFIGS / "teacher_graft.toml", cls=TeacherConfig).to_dict()
        run = cfg.to_dict()
        assert run["env"].pop("content_weight") == {"run": 4.0, "dash": 4.0} and graft["env"].pop("content_weight") == {}
        assert run["run"].pop("out_dir") == "runs/teacher_run" and graft["run"].pop("out_dir") == "runs/teacher_graft"
        assert run["run"].pop("total_steps") == 150_000_000 and graft["run"].pop("total_steps") == 130_000_000
        seed = run["run"].pop("seed_checkpoint")
        assert (CONFIGS.parent / seed).is_file(), seed
        graft["run"].pop("seed_checkpoint")
        assert run == graft


@pytest.mark.parametrize("folder", sorted(p.parent for p in (CONFIGS.parent / "policies").glob("*/manifest.json")
                                           if json.loads(p.read_text()).get("kind") == "teacher"), ids=lambda p: p.name)
def test_every_committed_teacher_bundle_loads_acts_resumes_and_carries_the_licence(folder):
    import torch
    from physhmr.runtime.stages import TeacherPolicy

    p = TeacherPolicy(folder)
    a = p.session.run(None, {p.input_name: np.zeros((1, obs_spec.TEACHER.size), np.float32)})[0]
    assert a.shape == (1, len(p.bundle.manifest["action"]["scale"])) == (1, 69) and np.isfinite(a).all()
    man = p.bundle.manifest
    assert man["data"]["licence"] == "CC BY-NC 4.0" and man["training"]["steps"] > 0
    assert "CC BY-NC 4.0" in (folder / "README.md").read_text()
    ck = torch.load(folder / "checkpoint.pt", map_location="cpu", weights_only=False)  # the resume point
    assert {"model", "optim", "steps", "fail_ema", "clip_names"} <= set(ck)
    assert ck["steps"] >= man["training"]["steps"] and len(ck["fail_ema"]) == len(ck["clip_names"])
