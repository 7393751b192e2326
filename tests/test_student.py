"""The visual-to-action student: shared observation builder, stream cache, env, DAgger/PPO runner, AMP,
energy, export and the runtime's default bundle."""

from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from physhmr.sim import obs_spec, procedural
from physhmr.sim import rotations as rot
from physhmr.sim import skeleton as sk
from physhmr.sim.observations import BodyState, self_obs, student_obs
from physhmr.sim.rays import ray_displacements, split_ray_obs
from physhmr.training.config import PPOConfig, StudentConfig, TeacherConfig, load_config

REPO = Path(__file__).resolve().parent.parent
ENCODER = REPO / "policies" / "encoder"
needs_encoder = pytest.mark.skipif(not (ENCODER / "encoder.onnx").is_file(), reason="policies/encoder not present")


def make_teacher_checkpoint(path: Path, action_scale: float = 0.2, base: str = "pd_ff", seed: int = 0) -> Path:
    from physhmr.training.ppo import ActorCritic

    torch.manual_seed(seed)
    cfg = TeacherConfig()
    cfg.env.action_scale = action_scale
    cfg.env.residual_base = base
    cfg.ppo.actor_hidden = [16]
    cfg.ppo.critic_hidden = [16]
    model = ActorCritic(obs_spec.TEACHER.size, sk.NUM_HINGES, cfg.ppo)
    with torch.no_grad():
        model.actor[-1].weight.normal_(0.0, 0.3)  # a teacher whose actions depend on its input
    torch.save({"model": model.state_dict(), "config": cfg.to_dict(), "obs_spec_version": obs_spec.OBS_SPEC_VERSION,
                "steps": 1234}, path)
    return path


def tiny_cfg(tmp_path: Path, teacher: Path, env: dict | None = None, **student) -> StudentConfig:
    over = {"env": {"num_envs": 4, "nthread": 1, "episode_steps": 60, **(env or {})},
            "ppo": {"horizon": 8, "epochs": 2, "minibatches": 2, "lr": 1e-3, "actor_hidden": [64], "critic_hidden": [32],
                    "critic_warmup_iters": 1},
            "run": {"out_dir": str(tmp_path / "run"), "seed_checkpoint": ""},
            "student": {"teacher_checkpoint": str(teacher), "encoder": str(ENCODER), "distill_iters": 2,
                        "beta_decay_iters": 2, "streams_per_clip": 2, "prefail_ticks": 8, **student},
            "amp": {"hidden": [32], "steps": 2, "batch": 32, "replay_size": 256}}
    return load_config(None, over, cls=StudentConfig)


def clips():
    return [procedural.walk(3.0), procedural.wave(3.0)]


# ----------------------------------------------------------------------------- observation


def test_student_obs_layout_and_parts():
    rng = np.random.default_rng(0)
    n = 3
    q = rot.normalize(rng.normal(size=(n, 24, 4)))
    s = BodyState(rng.normal(size=(n, 24, 3)), q, rng.normal(size=(n, 24, 3)), rng.normal(size=(n, 24, 3)))
    sites = rng.normal(size=(n, len(sk.SITE_NAMES), 3)) + np.array([0, 0, 1.0])
    feat = rng.normal(size=(n, obs_spec.FEATURE_DIM))
    K = np.array([[600.0, 0, 320], [0, 600.0, 240], [0, 0, 1]])
    T = np.eye(4)
    T[:3, :3] = rot.quat_to_mat(rot.normalize(rng.normal(size=4)))
    T[:3, 3] = [-3.0, 0.0, 1.2]
    # tau_bar_{t+1} (camera frame) chosen so that in the world it equals the current root: Δτ = identity
    R_root = rot.quat_to_mat(q[:, 0])
    R_cam = T[:3, :3].T @ R_root
    rrn = np.concatenate([R_cam[..., :, 0], R_cam[..., :, 1]], -1)
    px = rng.uniform(100, 500, (n, 12, 2))
    conf = rng.uniform(0, 1, (n, 12))
    obs = student_obs(s, sites, feat, rrn, px, conf, K, T)
    assert obs.shape == (n, obs_spec.STUDENT.size) == (n, 540) and obs.dtype == np.float32
    sl = obs_spec.STUDENT.slices()
    np.testing.assert_allclose(obs[:, :358], self_obs(s), atol=1e-6)
    np.testing.assert_allclose(obs[:, sl["feature"]], feat, atol=1e-6)
    np.testing.assert_allclose(obs[:, sl["delta_root_rot"]], np.tile([1, 0, 0, 0, 1, 0], (n, 1)), atol=1e-5)
    rays, rc = split_ray_obs(ray_displacements(px, conf, K, T, sites[:, sk.RAY_SITE_INDEX], q[:, 0]))
    np.testing.assert_allclose(obs[:, sl["rays"]], rays, atol=1e-5)
    np.testing.assert_allclose(obs[:, sl["ray_conf"]], rc, atol=1e-6)
    with pytest.raises(ValueError, match="feature has 5 values"):
        student_obs(s, sites, feat[:, :5], rrn, px, conf, K, T)


def test_runtime_fields_are_the_shared_builder():
    from physhmr.runtime.stages import fixed_camera, student_fields

    rng = np.random.default_rng(1)
    q = rot.normalize(rng.normal(size=(1, 24, 4)))
    s = BodyState(rng.normal(size=(1, 24, 3)), q, rng.normal(size=(1, 24, 3)), rng.normal(size=(1, 24, 3)))
    sites = rng.normal(size=(len(sk.SITE_NAMES), 3))
    K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
    from physhmr.runtime.synthetic_view import look_at
    cam = fixed_camera(K, look_at([-3, 0, 1.2], [0, 0, 1]), (640, 480))
    pose = SimpleNamespace(landmarks_px=rng.uniform(0, 600, (33, 2)), confidence=rng.uniform(0, 1, 33))
    feat = rng.normal(size=obs_spec.FEATURE_DIM)
    rrn = np.array([1.0, 0, 0, 0, 0.8, 0.6])
    f = student_fields(s, sites, feat, rrn, pose, cam)
    want = student_obs(s, sites[None], feat[None], rrn[None], pose.landmarks_px[sk.RAY_SITE_BLAZEPOSE][None],
                       pose.confidence[sk.RAY_SITE_BLAZEPOSE][None], K, cam.T_hat_c2w)[0]
    got = np.concatenate([f["self"], f["feature"], f["delta_root_rot"], f["rays"], f["ray_conf"]])
    np.testing.assert_allclose(got, want, atol=1e-6)


# ----------------------------------------------------------------------------- streams


def test_newest_at_or_before():
    from physhmr.training.student_streams import newest_at_or_before

    ok = np.array([1, 0, 1, 1, 0, 0, 1], bool)
    # t - 1 -> newest ok at or before it: t=0 -> 0 (clamped), 1 -> 0, 2 -> 0, 3 -> 2, 4 -> 3, 5 -> 3, 6 -> 3
    np.testing.assert_array_equal(newest_at_or_before(ok, 1), [0, 0, 0, 2, 3, 3, 3])
    np.testing.assert_array_equal(newest_at_or_before(ok, 0), [0, 0, 2, 3, 3, 3, 6])


def test_stream_delay_setting_reaches_the_streams():
    from physhmr.training.student import _stream_noise
    from physhmr.training.student_streams import newest_at_or_before
    from physhmr.training.synthetic import make_stream

    clip = procedural.walk(1.0)
    st = make_stream(clip, np.random.default_rng(0), noise=_stream_noise([-1, -1]))
    assert st.delay == -1
    # a negative delay: the frame after the simulation's tick (the last frame holds at the end)
    np.testing.assert_array_equal(newest_at_or_before(np.ones(5, bool), -1), [1, 2, 3, 4, 4])
    assert make_stream(clip, np.random.default_rng(0), noise=_stream_noise([1, 2])).delay in (1, 2)
    with pytest.raises(ValueError, match=r"student.stream_delay_ticks \[2, 1\]"):
        _stream_noise([2, 1])


@needs_encoder
def test_stream_cache_equals_the_streaming_encoder():
    """The cached per-tick encoder outputs equal stepping the encoder frame by frame as the pipeline does."""
    from physhmr.runtime.encoder import CausalEncoder
    from physhmr.training.noise_model import NoiseModel
    from physhmr.training.student_streams import StreamCache, stream_seed
    from physhmr.training.synthetic import Noise, make_stream

    clip = procedural.walk(3.0)
    enc = CausalEncoder(ENCODER)
    noise = Noise(model=NoiseModel.load())
    cache = StreamCache([clip], enc, 2, noise=noise, seed=5)
    so = cache.get(0, 1)
    assert cache.get(0, 1) is so and cache.built == 1
    st = make_stream(clip, np.random.default_rng(stream_seed(clip.name, 1, 5)), noise=noise)
    assert not st.received.all() or st.delay > 0  # the test exercises drops or delay
    stepper = CausalEncoder(ENCODER)
    per_frame, last, last_found = [], None, None
    for t in range(clip.num_frames):
        if st.received[t]:
            pr = SimpleNamespace(landmarks_px=st.landmarks_px[t], confidence=st.confidence[t], world=st.world[t],
                                 found=bool(st.found[t]))
            last = stepper.step(pr, st.K, float(st.dt[t]))
            if st.found[t]:
                last_found = t
        per_frame.append((last, last_found))
    for t in range(clip.num_frames):
        out, jf = per_frame[max(0, t - st.delay)]
        np.testing.assert_allclose(so.feature[t], out.feature, atol=2e-5)
        np.testing.assert_allclose(so.root_rot_next_cam[t], out.root_rot_next, atol=2e-5)
        if jf is not None:
            np.testing.assert_allclose(so.ray_px[t], st.landmarks_px[jf, sk.RAY_SITE_BLAZEPOSE], atol=1e-3)
            np.testing.assert_allclose(so.ray_conf[t], st.confidence[jf, sk.RAY_SITE_BLAZEPOSE], atol=1e-6)
    np.testing.assert_allclose(so.T_hat_c2w, st.T_hat_c2w)
    other = cache.get(0, 0)
    assert not np.allclose(other.feature, so.feature)  # another camera/noise seed, another stream


@needs_encoder
def test_stream_disk_cache_reads_back_what_was_built_and_never_a_stale_stream(tmp_path):
    """A stream read from the disk cache equals the built one (every array, Kin's pose and root included);
    other settings miss; a damaged file is rebuilt; a source edit changes the fingerprint."""
    from physhmr.runtime.encoder import CausalEncoder
    from physhmr.training.student_streams import STREAM_SOURCES, StreamCache, source_fingerprint

    clip = procedural.walk(2.0)
    enc = CausalEncoder(ENCODER)
    disk = tmp_path / "cache"
    a = StreamCache([clip], enc, 2, seed=5, root_estimate=True, kin_pose=True, disk=disk)
    so = a.get(0, 1)
    assert a.built == 1 and a.disk.writes == 1 and a.disk.hits == 0
    files = list(disk.rglob("*.npz"))
    assert len(files) == 1 and clip.name in files[0].name and not list(disk.rglob("*.tmp"))
    b = StreamCache([clip], enc, 2, seed=5, root_estimate=True, kin_pose=True, disk=disk)
    back = b.get(0, 1)
    assert b.built == 0 and b.disk.hits == 1 and back.key == so.key and back.delay == so.delay
    for k in ("feature", "root_rot_next_cam", "ray_px", "ray_conf", "K", "T_hat_c2w", "root_estimate"):
        np.testing.assert_array_equal(getattr(back, k), getattr(so, k), err_msg=k)
        assert getattr(back, k).dtype == getattr(so, k).dtype
    for x, y in zip(back.kin_pose, so.kin_pose):
        np.testing.assert_array_equal(x, y)
    # another stream seed, other outputs, another clip: not this stream
    for kw in ({"seed": 6, "root_estimate": True, "kin_pose": True}, {"seed": 5}):
        c = StreamCache([clip], enc, 2, disk=disk, **kw)
        assert c.disk.fingerprint != a.disk.fingerprint
        c.get(0, 1)
        assert c.built == 1 and c.disk.hits == 0
    other = procedural.walk(2.0, speed=0.8)
    other.name = clip.name
    c = StreamCache([other], enc, 2, seed=5, root_estimate=True, kin_pose=True, disk=disk)
    c.get(0, 1)
    assert c.built == 1 and c.disk.hits == 0  # same name, other motion
    # a damaged file is rebuilt and replaced
    files[0].write_bytes(b"not an npz")
    d = StreamCache([clip], enc, 2, seed=5, root_estimate=True, kin_pose=True, disk=disk)
    np.testing.assert_array_equal(d.get(0, 1).feature, so.feature)
    assert d.built == 1 and d.disk.writes == 1
    # the fingerprint covers the sources a stream depends on
    root = tmp_path / "pkg"
    for rel in ("sim/skeleton.py", "training/synthetic.py"):
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        (root / rel).write_text("x = 1\n")
    f0 = source_fingerprint(root, STREAM_SOURCES)
    (root / "training/synthetic.py").write_text("x = 2\n")
    assert source_fingerprint(root, STREAM_SOURCES) != f0


def test_stream_sources_cover_every_module_the_stream_code_imports():
    """The disk cache's fingerprint reads every package module a stream is built with (a fresh interpreter
    imports the stream code and Kin, as building a stream does), so no edit can leave a stale stream."""
    import json
    import subprocess
    import sys

    from physhmr.training.student_streams import PACKAGE_ROOT, STREAM_SOURCES

    code = ("import sys, json; import physhmr.training.student_streams, physhmr.runtime.kin, physhmr.sim.physics_spec;"
            "print(json.dumps(sorted(m.__file__ for n, m in sys.modules.items() if n.startswith('physhmr.') "
            "and getattr(m, '__file__', None) and not m.__file__.endswith('__init__.py'))))")
    files = json.loads(subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                                      check=True).stdout)
    root = PACKAGE_ROOT
    rel = {str(Path(f).resolve().relative_to(root)) for f in files}
    assert rel and not rel - set(STREAM_SOURCES), sorted(rel - set(STREAM_SOURCES))


@needs_encoder
def test_prebuild_streams_fills_the_runs_disk_cache_in_parallel_and_the_run_reads_them(tmp_path):
    from physhmr.runtime.encoder import CausalEncoder
    from physhmr.sim.motion import MotionLibrary
    from physhmr.training.student import make_stream_cache, prebuild_streams
    from physhmr.training.student_streams import build_stream_obs

    lib = MotionLibrary([procedural.walk(1.5), procedural.wave(1.5)]).save(tmp_path / "lib.npz")
    cfg = tiny_cfg(tmp_path, tmp_path / "unused.pt", stream_delay_ticks=[1, 2], runtime_reset=0.2)
    cfg.run.library = str(lib)
    r = prebuild_streams(cfg, workers=2, chunk=1, progress=False)
    assert r == {"streams": 4, "built": 4, "on_disk": 0, "clips": 2, "folder": str(tmp_path / "stream_cache")}
    enc = CausalEncoder(ENCODER)
    loaded = MotionLibrary.load(lib)
    cache = make_stream_cache(cfg, list(loaded), enc)  # what StudentRunner builds: the same fingerprint
    for c in range(2):
        for k in range(2):
            so = cache.get(c, k)
            ref = build_stream_obs(list(loaded)[c], (k, cfg.student.stream_seed), enc, noise=cache.noise, kin_pose=True)
            assert so.delay == ref.delay and so.delay in (1, 2)
            np.testing.assert_array_equal(so.feature, ref.feature)
            np.testing.assert_array_equal(so.kin_pose[2], ref.kin_pose[2])
    assert cache.built == 0 and cache.disk.hits == 4
    again = prebuild_streams(cfg, workers=1, progress=False)  # nothing left to build
    assert again["built"] == 0 and again["on_disk"] == 4
    cfg.student.stream_cache = ""
    with pytest.raises(ValueError, match="student.stream_cache is empty"):
        prebuild_streams(cfg, progress=False)


def test_stream_cache_setting_names_a_folder_beside_the_run():
    from physhmr.training.student import _stream_cache_dir

    assert _stream_cache_dir("", "runs/student") is None
    assert _stream_cache_dir("auto", "/tmp/x/runs/student") == Path("/tmp/x/runs/stream_cache")
    assert _stream_cache_dir("/tmp/y", "runs/student") == Path("/tmp/y")
    assert StudentConfig().student.stream_cache == "auto"


# ----------------------------------------------------------------------------- teacher + env


def test_teacher_scale_and_base_come_from_its_checkpoint(tmp_path):
    from physhmr.training.student_env import Teacher

    t = Teacher(make_teacher_checkpoint(tmp_path / "t.pt", action_scale=0.35, base="ref"))
    assert t.multiplier == 0.35 and t.residual_base == "ref" and t.steps == 1234
    with pytest.raises(FileNotFoundError, match="teacher checkpoint not found"):
        Teacher(tmp_path / "missing.pt")


def _env(tmp_path, env: dict | None = None, **student):
    from physhmr.runtime.encoder import CausalEncoder
    from physhmr.training.reference import ReferenceBank
    from physhmr.training.student_env import StudentEnv, Teacher
    from physhmr.training.student_streams import StreamCache

    cfg = tiny_cfg(tmp_path, make_teacher_checkpoint(tmp_path / "t.pt", action_scale=0.3, base="pd_ff"), env, **student)
    cs = clips()
    bank = ReferenceBank.from_clips(cs)
    streams = StreamCache(cs, CausalEncoder(ENCODER), 2, seed=3, root_estimate=student.get("guidance") == "root3d",
                          kin_pose=student.get("runtime_reset", 0) > 0)
    env = StudentEnv(bank, cfg.env, cfg.reward, cfg.student, cfg.weights, Teacher(cfg.student.teacher_checkpoint),
                     streams, seed=0)
    return env, bank


@needs_encoder
def test_student_env_shapes_targets_and_no_ground_truth(tmp_path):
    from physhmr.training.student_env import student_targets

    env, bank = _env(tmp_path)
    obs = env.reset()
    assert obs["student"].shape == (4, 540) and obs["teacher"].shape == (4, 934)
    assert np.isfinite(obs["student"]).all() and np.isfinite(obs["teacher"]).all()
    # the teacher's absolute target = pd_ff base of ref_{t+1} + its own scale (0.3 from its config) * mean
    a = env.teacher.act(obs["teacher"])
    g = bank.index(env.clip, env.frame + 1)
    base = bank.hinges[g] + sk.HINGE_KD / sk.HINGE_KP * bank.dof_vel[g]
    np.testing.assert_allclose(env.teacher_targets(obs), base + 0.3 * sk.ACTION_SCALE * np.clip(a, -1, 1), atol=1e-9)
    # the student observation does not read the reference: move it and only the teacher's input changes
    bank.body_pos += 0.3
    obs2 = env.observe()
    np.testing.assert_array_equal(obs2["student"], obs["student"])
    assert np.abs(obs2["teacher"] - obs["teacher"]).max() > 0.1
    bank.body_pos -= 0.3
    resets = 0
    for k in range(8):
        tg = env.teacher_targets(obs) + (0.0 if k < 5 else np.random.default_rng(k).normal(0, 1.5, (4, 69)))
        obs, rew, done, info = env.step_targets(tg)
        assert np.isfinite(rew).all() and info["amp_windows"].shape == (4, 10, 163)
        assert set(info["terms"]) == {"pos", "rot", "vel", "angvel", "power", "energy"}
        # only the reset envs' rows are observed again after auto-resets: the same as observing all
        fresh = env.observe()
        for key in ("student", "teacher"):
            np.testing.assert_array_equal(obs[key], fresh[key])
            np.testing.assert_array_equal(info["terminal_obs"][key][~done], obs[key][~done])
        resets += int(done.sum())
    assert resets > 0  # the perturbed steps end episodes
    np.testing.assert_allclose(student_targets(np.zeros((1, 69)))[0], sk.ACTION_OFFSET)
    np.testing.assert_allclose(student_targets(np.full((1, 69), 5.0))[0], sk.ACTION_OFFSET + sk.ACTION_SCALE)


@needs_encoder
def test_causal_teacher_sees_the_reference_as_old_as_the_students_frame(tmp_path):
    """student.teacher_causal: the teacher's input (and base) is the causal reference of ImitationEnv with each
    episode's stream delay, so its targets use no more of the motion than the student sees."""
    env, bank = _env(tmp_path, teacher_causal=True)
    obs = env.reset()
    delays = np.array([max(s.delay, 0) for s in env.stream])
    assert env.ref_causal.all()
    np.testing.assert_array_equal(env.ref_delay, delays)
    ref = env.observed_reference(env.next_ref_index())
    from physhmr.sim.observations import teacher_obs
    np.testing.assert_allclose(obs["teacher"], teacher_obs(env.sim_state(), ref), atol=1e-6)
    cur, nxt = env.causal_poses(np.arange(env.n))
    np.testing.assert_allclose(cur.hinges, bank.hinges[bank.index(env.clip, np.maximum(env.frame - delays, 0))])
    true = teacher_obs(env.sim_state(), bank.state(env.next_ref_index()))
    assert np.abs(obs["teacher"] - true).max() > 1e-3
    env.step_targets(env.teacher_targets(obs))  # the streams keep their delay across steps
    np.testing.assert_array_equal(env.ref_delay[env.ref_causal], delays[env.ref_causal])
    with pytest.raises(ValueError, match="teacher's training settings"):
        _env(tmp_path, env={"ref_causal_share": 0.5})


@needs_encoder
def test_no_global_guidance_zeroes_the_rays(tmp_path):
    env, _ = _env(tmp_path, guidance="none")
    o = env.reset()["student"]
    sl = obs_spec.STUDENT.slices()
    assert not o[:, sl["rays"]].any() and not o[:, sl["ray_conf"]].any() and o[:, sl["feature"]].any()
    with pytest.raises(ValueError, match="student.guidance"):
        _env(tmp_path, guidance="sideways")


def test_explicit_root_guidance_is_the_heading_frame_displacement():
    """'root3d' (Table 3's explicit 3-D root): rays[0:3] = R_heading^-1 (estimate - sim root), the rest of the
    guidance zero; 'rays' leaves the observation as it is; an unknown mode is refused."""
    from physhmr.sim.observations import apply_guidance

    rng = np.random.default_rng(4)
    n = 2
    yaw = np.array([0.0, np.pi / 2])
    q = np.zeros((n, 24, 4))
    q[..., 0] = np.cos(yaw / 2)[:, None]
    q[..., 3] = np.sin(yaw / 2)[:, None]
    s = BodyState(rng.normal(size=(n, 24, 3)), q, np.zeros((n, 24, 3)), np.zeros((n, 24, 3)))
    obs = rng.normal(size=(n, obs_spec.STUDENT.size)).astype(np.float32)
    est = s.body_pos[:, 0] + np.array([1.0, 0.0, 0.2])  # 1 m along world +x, 0.2 m up
    out = apply_guidance(obs, "root3d", s, est)
    sl = obs_spec.STUDENT.slices()
    r = out[:, sl["rays"]]
    np.testing.assert_allclose(r[0, :3], [1.0, 0.0, 0.2], atol=1e-6)  # heading = world
    np.testing.assert_allclose(r[1, :3], [0.0, -1.0, 0.2], atol=1e-6)  # facing +y: +x is to the right (-y)
    assert not r[:, 3:].any() and not out[:, sl["ray_conf"]].any()
    keep = np.ones(obs.shape[1], bool)
    keep[sl["rays"]] = keep[sl["ray_conf"]] = False
    np.testing.assert_array_equal(out[:, keep], obs[:, keep])
    assert apply_guidance(obs, "rays") is obs
    with pytest.raises(ValueError, match="root3d"):
        apply_guidance(obs, "root3d")
    with pytest.raises(ValueError, match="guidance"):
        apply_guidance(obs, "sideways")


@needs_encoder
def test_root_estimate_of_the_stream_is_the_runtimes_kin(tmp_path):
    """The 'root3d' stream input equals Kin run frame by frame with the streaming encoder (as the harness's
    kin_ticks does), shown delay ticks late; the env observes it in place of the rays."""
    from physhmr.runtime.encoder import CausalEncoder
    from physhmr.training import bench_policies as BP
    from physhmr.training.noise_model import NoiseModel
    from physhmr.training.student_streams import stream_obs, stream_seed
    from physhmr.training.synthetic import Noise, make_stream

    clip = procedural.walk(2.0)
    noise = Noise(model=NoiseModel.load())
    st = make_stream(clip, np.random.default_rng(stream_seed(clip.name, 0, 11)), noise=noise)
    so = stream_obs(st, CausalEncoder(ENCODER), root_estimate=True)
    ks = BP.kin_ticks(SimpleNamespace(kin_config=None, encoder_path=ENCODER, fps=30.0), st)
    want = np.array([k.root_pos for k in ks])
    seen = np.array([k.valid for k in ks]) | (np.arange(len(ks)) > np.argmax([k.valid for k in ks]))
    np.testing.assert_allclose(so.root_estimate[seen], want[seen], atol=1e-3)
    assert stream_obs(st, CausalEncoder(ENCODER)).root_estimate is None  # only built when asked
    # the reset poses: Kin's whole estimate at each tick, the same frames (NaN before Kin's first estimate)
    kp = stream_obs(st, CausalEncoder(ENCODER), kin_pose=True).kin_pose
    valid = np.isfinite(kp[2][:, 0])
    assert valid.sum() > len(valid) // 2
    np.testing.assert_allclose(kp[0][valid], want[valid], atol=1e-3)
    np.testing.assert_allclose(kp[2][valid], np.array([k.hinges for k in ks])[valid], atol=1e-4)
    dots = np.abs((kp[1][valid] * np.array([k.root_quat for k in ks])[valid]).sum(-1))
    np.testing.assert_allclose(dots, 1.0, atol=1e-5)

    env, _ = _env(tmp_path, guidance="root3d")
    o = env.reset()["student"]
    sl = obs_spec.STUDENT.slices()
    r = o[:, sl["rays"]]
    assert np.abs(r[:, :3]).max() > 0 and not r[:, 3:].any() and not o[:, sl["ray_conf"]].any()


def _held(clip, every: int = 3):
    """A Kin-like per-tick estimate of ``clip``: every ``every``-th tick holds the previous one (a frame
    without a new estimate), NaN before the second tick (no estimate yet)."""
    pos, quat, hinges = clip.root_pos.copy(), clip.root_quat.copy(), clip.hinges.copy()
    for j in range(every, len(hinges), every):
        pos[j], quat[j], hinges[j] = pos[j - 1], quat[j - 1], hinges[j - 1]
    for x in (pos, quat, hinges):
        x[0] = np.nan
    return pos, quat, hinges


def test_runtime_placement_is_the_runtimes_start_and_fall_reset():
    """Training's runtime-style starts decide as the runtime does (runtime.stages on Kin's history): a walker
    is placed with start_velocity of its velocity (a moving start) or, as a fall reset, reset_velocity of its
    last one; a standing person at rest, tipped over a standing stance (start) or over the feet (reset)."""
    from physhmr.runtime.pipeline import PipelineConfig
    from physhmr.training.student_env import runtime_placement

    cfg = PipelineConfig()
    dt = 1 / 30
    walk = _held(procedural.walk(2.0, speed=1.2))
    t = 40
    pose, plan = runtime_placement(walk, t, dt)
    np.testing.assert_array_equal(pose.hinges, walk[2][t])
    assert plan["balance"] is False
    v = plan["root_linvel"]
    assert v[0] == pytest.approx(cfg.start_velocity * 1.2, rel=0.15) and abs(v[1]) < 0.15
    assert np.abs(plan["hinge_vel"]).max() > 0.5  # the legs swing
    pose, plan = runtime_placement(walk, t, dt, fall=True)
    assert plan["balance"] is False
    assert plan["root_linvel"][0] == pytest.approx(cfg.reset_velocity * 1.2, rel=0.3)
    stand = _held(procedural.stand(2.0, sway=0.05))  # a standing person: the estimates differ, the root stays
    assert runtime_placement(stand, t, dt)[1] == {"balance": "stance"}
    assert runtime_placement(stand, t, dt, fall=True)[1] == {"balance": True}
    # Kin's first estimate: no history -- the acquisition's placement, or a fall reset at rest over the stance
    assert runtime_placement(walk, 1, dt)[1] == {"balance": "stance"}
    assert runtime_placement(walk, 1, dt, fall=True)[1] == {"balance": "stance"}
    # the settings are the runtime's: a config without the moving start places every start at rest
    assert runtime_placement(walk, t, dt, cfg=PipelineConfig(start_velocity=0.0))[1] == {"balance": "stance"}


@needs_encoder
def test_runtime_reset_episodes_start_where_the_runtime_puts_the_humanoid(tmp_path):
    """student.runtime_reset = 1: every episode (where Kin has an estimate) starts at Kin's pose of that tick,
    placed by runtime_placement (velocities included), lifted clear of the floor; 0: reference-state
    initialisation with the reference's velocities."""
    from physhmr.sim.shadow import RESET_LIFT, SITE_SOLE
    from physhmr.training.student_env import runtime_placement

    for fall_share in (0.0, 1.0):
        env, bank = _env(tmp_path, runtime_reset=1.0, runtime_reset_fall_share=fall_share)
        env.reset()
        kin = [env.stream[i].kin_pose for i in range(env.n)]
        ts = [min(int(env.frame[i]), len(kin[i][2]) - 1) for i in range(env.n)]
        ok = np.array([np.isfinite(k[2][t, 0]) for k, t in zip(kin, ts)])
        assert ok.any() and env.runtime_resets == ok.sum()
        for i in np.nonzero(ok)[0]:
            pose, plan = runtime_placement(kin[i], ts[i], env.dt, fall=bool(fall_share))
            np.testing.assert_allclose(env.sim.hinge_pos[i], np.clip(pose.hinges, sk.HINGE_LIMITS[:, 0],
                                                                     sk.HINGE_LIMITS[:, 1]), atol=1e-9)
            np.testing.assert_allclose(env.sim.hinge_vel[i], plan.get("hinge_vel", np.zeros(sk.NUM_HINGES)), atol=1e-9)
            if "root_linvel" in plan:
                np.testing.assert_allclose(env.sim.body_vel[i, 0], plan["root_linvel"], atol=1e-9)
        assert env.runtime_moving == sum("hinge_vel" in runtime_placement(kin[i], ts[i], env.dt, bool(fall_share))[1]
                                         for i in np.nonzero(ok)[0])
        assert (env.sim.site_pos[ok][:, :, 2].min(-1) >= RESET_LIFT + SITE_SOLE - 1e-6).all()
        g = bank.index(env.clip, env.frame)
        assert not np.allclose(env.sim.hinge_pos[ok], bank.hinges[g][ok], atol=1e-3)  # not the reference pose
    with pytest.raises(ValueError, match="student.runtime_reset_fall_share must be a share in"):
        _env(tmp_path, runtime_reset=1.0, runtime_reset_fall_share=1.5)

    env0, bank0 = _env(tmp_path, runtime_reset=0.0)
    env0.reset()
    g = bank0.index(env0.clip, env0.frame)
    np.testing.assert_allclose(env0.sim.hinge_pos, bank0.hinges[g], atol=1e-9)
    assert env0.runtime_resets == 0 and np.abs(env0.sim.hinge_vel).max() > 0

    env1, bank1 = _env(tmp_path, env={"rest_start": 1.0})  # the reference pose at rest, lifted like a reset
    env1.reset()
    g = bank1.index(env1.clip, env1.frame)
    np.testing.assert_allclose(env1.sim.hinge_pos, bank1.hinges[g], atol=1e-9)
    assert env1.rest_starts == env1.n and np.abs(env1.sim.hinge_vel).max() == 0.0
    assert (env1.sim.site_pos[:, :, 2].min(-1) >= RESET_LIFT + SITE_SOLE - 1e-6).all()


# ----------------------------------------------------------------------------- rewards, AMP, PPO


def test_energy_term_on_a_known_trajectory():
    from physhmr.training.rewards import energy_term

    dt = 1 / 30
    # q̇ rises by 0.1 rad/s per step on every hinge: q̈ = 3 rad/s², mean q̈² = 9 -> R = -w * 9
    v0 = np.zeros((2, 69))
    v1 = v0 + 0.1
    np.testing.assert_allclose(energy_term(v0, v1, dt, 0.5), [-4.5, -4.5])
    v1[1, :3] = 0.1 + 30 * dt  # three hinges of env 1 accelerate 30 rad/s² more: q̈ = 33 there
    np.testing.assert_allclose(energy_term(v0, v1, dt, 1.0)[1], -(66 * 9 + 3 * 33.0 ** 2) / 69)


def test_amp_discriminator_separates_real_from_noised_windows():
    from physhmr.training.amp import AMP, bank_amp_frames, style_reward, window_indices
    from physhmr.training.config import AMPConfig
    from physhmr.training.reference import ReferenceBank
    from physhmr.training.student import real_amp_windows

    torch.manual_seed(0)
    bank = ReferenceBank.from_clips([procedural.walk(4.0), procedural.wave(4.0)])
    frames = bank_amp_frames(bank)
    assert frames.shape == (len(bank.hinges), obs_spec.AMP_FRAME.size)
    wins = real_amp_windows(bank)
    assert wins.shape[1] == 10 and (np.diff(wins, axis=1) == 1).all()  # consecutive frames of one clip
    amp = AMP(AMPConfig(hidden=[64], steps=1, batch=64, replay_size=512, lr=1e-3), frames, wins, seed=0)
    rng = np.random.default_rng(0)
    real = torch.from_numpy(frames[wins[:256]])

    def fake():
        return real + torch.from_numpy(rng.normal(0, 0.5, real.shape).astype(np.float32))

    for _ in range(150):
        logs = amp.update(fake())
    assert logs["amp/d_real"] > 0.4 and logs["amp/d_fake"] < -0.4, logs
    assert amp.replay_n == 512
    r_real, r_fake = amp.reward(real).mean(), amp.reward(fake()).mean()
    assert r_real > r_fake + 0.3
    np.testing.assert_allclose(style_reward(torch.tensor([1.0, -1.0, 3.0, 5.0])).numpy(), [1.0, 0.0, 0.0, 0.0])
    np.testing.assert_allclose(style_reward(torch.tensor([0.0])).numpy(), [0.75])
    idx = window_indices(bank, np.array([1]), np.array([3]))  # frames before the clip start repeat frame 0
    np.testing.assert_array_equal(idx[0], bank.starts[1] + np.array([0, 0, 0, 0, 0, 0, 0, 1, 2, 3]))


def test_amp_logit_regularisation_and_weight_decay_keep_the_discriminator_off_its_targets():
    from physhmr.training.amp import AMP, bank_amp_frames
    from physhmr.training.config import AMPConfig
    from physhmr.training.reference import ReferenceBank
    from physhmr.training.student import real_amp_windows

    bank = ReferenceBank.from_clips([procedural.walk(4.0), procedural.wave(4.0)])
    frames, wins = bank_amp_frames(bank), real_amp_windows(bank)
    real = torch.from_numpy(frames[wins[:256]])
    out = {}
    for reg in (0.0, 0.5):
        torch.manual_seed(0)
        amp = AMP(AMPConfig(hidden=[64], steps=1, batch=64, replay_size=512, lr=1e-3, logit_reg=reg,
                            weight_decay=reg / 500), frames, wins, seed=0)
        rng = np.random.default_rng(0)
        for _ in range(120):  # an easy task: fakes are real windows plus large noise
            logs = amp.update(real + torch.from_numpy(rng.normal(0, 2.0, real.shape).astype(np.float32)))
        with torch.no_grad():
            out[reg] = (float(amp.disc.output_weight().norm()), logs["amp/d_real"] - logs["amp/d_fake"], logs["amp/loss"])
    (w0, gap0, loss0), (w1, gap1, loss1) = out[0.0], out[0.5]
    assert w1 < 0.85 * w0, out  # the output layer is held small ...
    assert gap1 < gap0 - 0.05, out  # ... so D(real) - D(fake) stays further from its saturated 2
    assert loss1 > loss0, out  # the penalties are part of the loss


def test_asymmetric_critic_storage_and_masked_surrogate():
    from physhmr.training.ppo import PPO, ActorCritic

    torch.manual_seed(0)
    cfg = PPOConfig(horizon=3, epochs=1, minibatches=1, actor_hidden=[8], critic_hidden=[8])
    m = ActorCritic(5, 2, cfg, critic_obs_dim=7)
    ppo = PPO(m, cfg, num_envs=2, obs_dim=5, act_dim=2, critic_obs_dim=7)
    for t in range(3):
        o, c = torch.randn(2, 5), torch.randn(2, 7)
        a, logp, v = ppo.act(o, c)
        assert v.shape == (2,)
        ppo.process_env_step(o, a, logp, v, torch.ones(2), torch.zeros(2, dtype=torch.bool),
                             torch.zeros(2, dtype=torch.bool), o, critic_obs=c, terminal_critic_obs=c,
                             mask=torch.zeros(2, dtype=torch.bool))
    assert ppo.storage.critic_obs.shape == (3, 2, 7)
    ppo.compute_returns(torch.randn(2, 5), torch.randn(2, 7))
    logs = ppo.update()
    assert logs["loss/policy"] == 0.0  # every step was the teacher's: no surrogate
    with pytest.raises(ValueError, match="critic_obs"):
        ppo.storage.add(o, a, logp, v, torch.ones(2), torch.zeros(2))


def test_beta_and_phases():
    from physhmr.training.student import beta_at, phase_at

    cfg = StudentConfig()
    cfg.student.distill_iters, cfg.student.beta_decay_iters, cfg.ppo.critic_warmup_iters = 10, 4, 3
    assert [beta_at(i, cfg) for i in range(6)] == [1.0, 0.75, 0.5, 0.25, 0.0, 0.0]
    assert [phase_at(i, cfg) for i in (0, 9, 10, 12, 13)] == ["distill", "distill", "warmup", "warmup", "ppo"]
    cfg.student.distill = False  # PPO only: no teacher actions, warm-up first
    assert beta_at(0, cfg) == 0.0 and phase_at(0, cfg) == "warmup" and phase_at(3, cfg) == "ppo"
    cfg.student.distill, cfg.student.ppo = True, False  # distillation only
    assert phase_at(500, cfg) == "distill"


def test_student_config_rejects_unknown_fields():
    with pytest.raises(ValueError, match="unknown field 'betta'"):
        load_config(None, {"student": {"betta": 1}}, cls=StudentConfig)


@pytest.mark.parametrize("path", sorted((REPO / "configs" / "student_ablations").glob("*.toml"))
                         + [REPO / "configs" / "student.toml", REPO / "configs" / "student_causal.toml",
                            REPO / "configs" / "student_runtime_start.toml", REPO / "configs" / "student_graft_causal.toml",
                            REPO / "configs" / "student_mirror.toml", REPO / "configs" / "student_control.toml",
                            REPO / "configs" / "student_control_warm.toml", REPO / "configs" / "student_anneal.toml",
                            REPO / "configs" / "student_replay.toml", REPO / "configs" / "student_replay_all.toml",
                            REPO / "configs" / "student_replay_x4.toml", REPO / "configs" / "student_wide.toml",
                            REPO / "configs" / "student_wider.toml", REPO / "configs" / "student_all.toml",
                            REPO / "configs" / "student_all_run.toml", REPO / "configs" / "student_walk_run.toml",
                            REPO / "configs" / "student_soup.toml", REPO / "configs" / "student_walk_causal.toml",
                            REPO / "configs" / "student_mirror_run.toml", REPO / "configs" / "student_graft_run.toml"],
                         ids=lambda p: p.stem)
def test_student_configs_load(path):
    cfg = load_config(path, cls=StudentConfig)
    from physhmr.sim.observations import GUIDANCE_MODES
    assert cfg.student.guidance in GUIDANCE_MODES
    if path.stem == "student_causal":  # the causal teacher at the streams' own delay, in its own run folder
        assert cfg.student.teacher_causal and list(cfg.student.stream_delay_ticks) == [1, 2]
        assert cfg.student.teacher_checkpoint == "policies/teacher_causal/checkpoint.pt"
        assert cfg.run.out_dir == "runs/student_causal"
    if path.stem == "student_graft_causal":  # the causal graft teacher, streams at the runtime's delay, its own folder
        assert cfg.student.teacher_causal and list(cfg.student.stream_delay_ticks) == [1, 2]
        assert cfg.run.graft_arms == 200 and cfg.run.out_dir == "runs/student_graft_causal"
        assert cfg.student.runtime_reset > 0  # its streams carry Kin's poses
        for ck in (cfg.student.teacher_checkpoint, cfg.run.seed_checkpoint):
            assert (REPO / ck).is_file(), ck
    if path.stem == "student_mirror":  # the default's recipe plus the mirror images, its own folder
        base = load_config(REPO / "configs" / "student_graft.toml", cls=StudentConfig)
        assert cfg.run.mirror and not base.run.mirror and cfg.run.out_dir == "runs/student_mirror"
        assert cfg.student.teacher_checkpoint == base.student.teacher_checkpoint and cfg.run.graft_arms == 200
        assert (REPO / cfg.run.seed_checkpoint).is_file()
    if path.stem == "student_control":  # the default's recipe continued, nothing else changed but its folder
        mirror = load_config(REPO / "configs" / "student_mirror.toml", cls=StudentConfig).to_dict()
        ctl = cfg.to_dict()
        assert ctl["run"].pop("out_dir") == "runs/student_control" and mirror["run"].pop("out_dir") == "runs/student_mirror"
        assert mirror["run"].pop("mirror") and not ctl["run"].pop("mirror")
        assert ctl == mirror  # the mirror run's control: only run.mirror differs
    if path.stem == "student_control_warm":  # the control with Adam's moments estimated first, its own folder
        ctl = load_config(REPO / "configs" / "student_control.toml", cls=StudentConfig).to_dict()
        warm = cfg.to_dict()
        assert warm["run"].pop("out_dir") == "runs/student_control_warm" and ctl["run"].pop("out_dir")
        assert warm["student"].pop("adam_warmup_iters") > 0 and ctl["student"].pop("adam_warmup_iters") == 0
        assert warm == ctl
    if path.stem == "student_anneal":  # the warm control continued, PPO's learning rate annealed, its own folder
        from physhmr.training.student import ppo_lr_at
        warm = load_config(REPO / "configs" / "student_control_warm.toml", cls=StudentConfig)
        a, b = cfg.student.ppo_lr_anneal
        assert a == 49_160_192 and b == cfg.run.total_steps and cfg.run.keep_checkpoints
        assert ppo_lr_at(a, cfg) == warm.student.ppo_lr and ppo_lr_at(b, cfg) == 0.0
        ann, w = cfg.to_dict(), warm.to_dict()
        for d in (ann, w):
            for k in ("out_dir", "total_steps", "keep_checkpoints"):
                d["run"].pop(k)
            for k in ("ppo_lr_anneal", "ppo_lr_final"):
                d["student"].pop(k)
        assert ann == w
    if path.stem == "student_replay":  # the warm control with the distillation replay, its own folder and stop
        warm = load_config(REPO / "configs" / "student_control_warm.toml", cls=StudentConfig)
        assert cfg.student.replay_size > 0 and warm.student.replay_size == 0 and not cfg.student.replay_all_states
        assert cfg.run.total_steps == 49_160_192 and cfg.run.keep_checkpoints and cfg.run.out_dir == "runs/student_replay"
        rep, w = cfg.to_dict(), warm.to_dict()
        for d in (rep, w):
            for k in ("out_dir", "total_steps", "keep_checkpoints"):
                d["run"].pop(k)
            for k in ("replay_size", "replay_coef", "prefail_ticks"):
                d["student"].pop(k)
        assert rep == w
    if path.stem == "student_replay_all":  # the replay of every visited state: only that, its size and folder
        rep = load_config(REPO / "configs" / "student_replay.toml", cls=StudentConfig).to_dict()
        every = cfg.to_dict()
        assert every["student"].pop("replay_all_states") and not rep["student"].pop("replay_all_states")
        assert every["student"].pop("replay_size") > rep["student"].pop("replay_size")
        assert every["run"].pop("out_dir") == "runs/student_replay_all" and rep["run"].pop("out_dir")
        assert every == rep
    if path.stem == "student_replay_x4":  # the replay weighted 4 x: only that and its folder
        rep = load_config(REPO / "configs" / "student_replay.toml", cls=StudentConfig).to_dict()
        x4 = cfg.to_dict()
        assert x4["student"].pop("replay_coef") == 4 * rep["student"].pop("replay_coef")
        assert x4["run"].pop("out_dir") == "runs/student_replay_x4" and rep["run"].pop("out_dir")
        assert x4 == rep
    if path.stem in ("student_wide", "student_wider"):  # the warm control with a wider actor: only that, its stop, folder
        warm = load_config(REPO / "configs" / "student_control_warm.toml", cls=StudentConfig).to_dict()
        wide = cfg.to_dict()
        factor = 2 if path.stem == "student_wide" else 4
        assert wide["ppo"].pop("actor_hidden") == [factor * h for h in warm["ppo"].pop("actor_hidden")]
        assert wide["student"].pop("widen_actor") and not warm["student"].pop("widen_actor")
        assert wide["run"].pop("out_dir") == f"runs/{path.stem}" and wide["run"].pop("keep_checkpoints")
        assert wide["run"].pop("total_steps") == 49_160_192
        for k in ("out_dir", "keep_checkpoints", "total_steps"):
            warm["run"].pop(k)
        assert wide == warm
    if path.stem == "student_all":  # the warm control on every train clip: only the filter, its stop, folder, resume point
        warm = load_config(REPO / "configs" / "student_control_warm.toml", cls=StudentConfig).to_dict()
        every = cfg.to_dict()
        assert every["run"].pop("clip_filter") == [] and "walk" in warm["run"].pop("clip_filter")
        assert every["run"].pop("out_dir") == "runs/student_all" and every["run"].pop("keep_checkpoints")
        assert every["run"].pop("total_steps") > 50_000_000
        seed = every["run"].pop("seed_checkpoint")
        assert (REPO / seed).is_file(), seed  # its committed resume point
        for k in ("out_dir", "keep_checkpoints", "total_steps", "seed_checkpoint"):
            warm["run"].pop(k)
        assert every == warm
    if path.stem == "student_all_run":  # the all-clip student re-pointed at the teacher that runs: only that, its folder
        every = load_config(REPO / "configs" / "student_all.toml", cls=StudentConfig).to_dict()
        run = cfg.to_dict()
        assert run["student"].pop("teacher_checkpoint") == "policies/teacher_run/checkpoint.pt"
        assert every["student"].pop("teacher_checkpoint") == "policies/teacher_graft/checkpoint.pt"
        assert (REPO / cfg.student.teacher_checkpoint).is_file()  # the committed teacher
        assert run["run"].pop("out_dir") == "runs/student_all_run" and every["run"].pop("out_dir") == "runs/student_all"
        assert run == every
    if path.stem == "student_walk_run":  # the warm control distilled from the teacher that runs: only that, folder, snapshots
        warm = load_config(REPO / "configs" / "student_control_warm.toml", cls=StudentConfig).to_dict()
        walk = cfg.to_dict()
        assert walk["student"].pop("teacher_checkpoint") == "policies/teacher_run/checkpoint.pt"
        assert warm["student"].pop("teacher_checkpoint") == "policies/teacher_graft/checkpoint.pt"
        assert walk["run"].pop("out_dir") == "runs/student_walk_run" and walk["run"].pop("keep_checkpoints")
        seed = walk["run"].pop("seed_checkpoint")
        assert seed == "policies/student_walk_run/checkpoint.pt" and (REPO / seed).is_file()  # its committed resume point
        for k in ("out_dir", "keep_checkpoints", "seed_checkpoint"):
            warm["run"].pop(k)
        assert walk == warm
    if path.stem == "student_walk_causal":  # the warm control distilled from a third teacher: only that, folder, snapshots
        warm = load_config(REPO / "configs" / "student_control_warm.toml", cls=StudentConfig).to_dict()
        ct = cfg.to_dict()
        assert ct["student"].pop("teacher_checkpoint") == "policies/teacher_graft_causal/checkpoint.pt"
        assert (REPO / cfg.student.teacher_checkpoint).is_file() and not cfg.student.teacher_causal
        warm["student"].pop("teacher_checkpoint")
        assert ct["run"].pop("out_dir") == "runs/student_walk_causal" and ct["run"].pop("keep_checkpoints")
        assert ct["run"].pop("seed_checkpoint") == warm["run"].pop("seed_checkpoint") == "policies/student_graft/checkpoint.pt"
        for k in ("out_dir", "keep_checkpoints"):
            warm["run"].pop(k)
        assert ct == warm
    if path.stem == "student_soup":  # the default (a weight soup) continued with its newer parent's recipe, own folder
        walk = load_config(REPO / "configs" / "student_walk_run.toml", cls=StudentConfig).to_dict()
        soup = cfg.to_dict()
        assert soup["run"].pop("out_dir") == "runs/student_soup" and walk["run"].pop("out_dir") == "runs/student_walk_run"
        seed = soup["run"].pop("seed_checkpoint")
        assert seed == "policies/default/checkpoint.pt" and (REPO / seed).is_file()  # the runtime's default bundle
        walk["run"].pop("seed_checkpoint")
        assert soup == walk
    if path.stem in ("student_mirror_run", "student_graft_run"):  # walk_run's recipe on other motion, own folder
        walk = load_config(REPO / "configs" / "student_walk_run.toml", cls=StudentConfig).to_dict()
        other = cfg.to_dict()
        assert other["run"].pop("out_dir") == f"runs/{path.stem}" and walk["run"].pop("out_dir")
        seed = other["run"].pop("seed_checkpoint")
        assert seed == "policies/student_graft/checkpoint.pt" and (REPO / seed).is_file()  # walk_run's own start
        walk["run"].pop("seed_checkpoint")
        if path.stem == "student_mirror_run":
            assert other["run"].pop("mirror") and not walk["run"].pop("mirror")
        else:
            assert (other["run"].pop("graft_arms"), walk["run"].pop("graft_arms")) == (400, 200)
            assert (other["env"].pop("graft_share_max"), walk["env"].pop("graft_share_max")) == (0.4, 0.25)
        assert other == walk
    if path.stem == "student_runtime_start":  # the committed student's line, a share of runtime placements
        base = load_config(REPO / "configs" / "student.toml", cls=StudentConfig)
        assert cfg.student.runtime_reset == 0.3 and base.student.runtime_reset == 0.0
        assert cfg.student.teacher_checkpoint == base.student.teacher_checkpoint
        assert cfg.run.out_dir == "runs/student_rr" and cfg.run.seed_checkpoint == "policies/student_rr/checkpoint.pt"
        assert (REPO / cfg.run.seed_checkpoint).is_file()  # its committed resume point


# ----------------------------------------------------------------------------- runner, export, runtime


@needs_encoder
def test_runner_distils_resumes_exports_and_the_runtime_runs_it(tmp_path, monkeypatch):
    from physhmr.training.student import StudentRunner, export_from_checkpoint, export_from_runner

    teacher = make_teacher_checkpoint(tmp_path / "t.pt")
    cfg = tiny_cfg(tmp_path, teacher, distill_iters=12, beta_decay_iters=6)
    r = StudentRunner(cfg, clips=clips(), quiet=True)
    from physhmr.training.ppo import ActorCritic
    from physhmr.training.student import C_DIM, S_DIM, distill_loss

    rows = [r.iterate() for _ in range(12)]
    assert [row["phase"] for row in rows] == ["distill"] * 12
    assert rows[0]["beta"] == 1.0 and rows[-1]["beta"] == 0.0 and rows[-1]["teacher_share"] == 0.0
    assert 0.0 < rows[3]["teacher_share"] < 1.0
    # the student learned the teacher's targets: on the last rollout it beats an untrained student
    s_last = r.ppo.storage.obs.reshape(-1, S_DIM)
    t_last = r.teacher_targets.reshape(-1, sk.NUM_HINGES)
    fresh = ActorCritic(S_DIM, sk.NUM_HINGES, cfg.ppo, critic_obs_dim=C_DIM)
    fresh.obs_norm.load_state_dict(r.model.obs_norm.state_dict())
    with torch.no_grad():
        trained, untrained = (float(distill_loss(m.act_mean(s_last), t_last)) for m in (r.model, fresh))
    assert trained < 0.5 * untrained, (trained, untrained)
    for k in ("reward/pos", "reward/amp", "reward/energy", "reward/power", "amp/d_real", "amp/d_fake"):
        assert np.isfinite(rows[-1][k]), k
    row = r.iterate()
    assert row["phase"] == "warmup"
    r.save_checkpoint()
    r2 = StudentRunner(cfg, resume=True, clips=clips(), quiet=True)
    assert r2.iteration == 13 and r2.steps == r.steps
    # the resumed run reads the first run's streams back from runs' stream_cache instead of building them
    assert r.streams.disk.dir.parent == tmp_path / "stream_cache" and r.streams.disk.writes == r.streams.built > 0
    for a, b in zip(r.model.state_dict().values(), r2.model.state_dict().values()):
        assert torch.equal(a, b)
    row2 = r2.iterate()
    assert r2.streams.built == 0 and row2["streams_from_disk"] > 0 and row2["streams_built"] == 0
    assert row2["phase"] == "ppo"
    # export: the bundle loads, matches torch, carries the contract, and drives the runtime in v2a
    folder = export_from_runner(r2, tmp_path / "default", metrics={"note": "test"})
    import json
    man = json.loads((folder / "manifest.json").read_text())
    assert man["kind"] == "student" and man["action"]["mode"] == "absolute"
    assert man["data"]["licence"] == "CC BY-NC 4.0" and man["training"]["steps"] == r2.steps
    assert man["obs_spec_version"] == obs_spec.OBS_SPEC_VERSION and man["reward"]["weights"]["alpha_amp"] == 0.5
    assert "non-commercial" in (folder / "README.md").read_text()
    ck = torch.load(folder / "checkpoint.pt", weights_only=False)
    assert "optim" not in ck and ck["iteration"] == 14
    again = export_from_checkpoint(r2.checkpoint_path, tmp_path / "again")
    assert (again / "policy.onnx").is_file()

    from _runtime_helpers import make_teacher_bundle, synthetic
    from physhmr.runtime import stages
    from physhmr.runtime.pipeline import Pipeline, PipelineConfig

    monkeypatch.setattr(stages, "DEFAULT_STUDENT", folder)  # what policies/default is for the runtime
    tb = make_teacher_bundle(tmp_path / "teacher")
    clip = procedural.wave(1.0)
    opened, _ = synthetic(clip)
    p = Pipeline(opened, PipelineConfig(mode="auto", teacher=str(tb), progress=False))
    assert p.mode == "v2a" and p.student.bundle.folder == folder
    s = p.run()
    assert s.ticks == clip.num_frames and s.nan_skipped == 0


def test_resume_from_a_slim_checkpoint_estimates_adams_moments_before_moving_a_weight(tmp_path):
    from physhmr.training.student import StudentRunner

    teacher = make_teacher_checkpoint(tmp_path / "t.pt")
    cfg = tiny_cfg(tmp_path, teacher, distill_iters=3, beta_decay_iters=2)
    r = StudentRunner(cfg, clips=clips(), quiet=True)
    for _ in range(3):
        r.iterate()
    slim = r.save_slim(tmp_path / "seed" / "checkpoint.pt")
    assert "optim" not in torch.load(slim, weights_only=False)

    def weights(runner):
        sd = runner.model.state_dict()
        return {k: v.clone() for k, v in sd.items() if "norm" not in k}  # (the obs normalisers keep counting)

    def adam_steps(opt):
        return sorted({int(st["step"]) for st in opt.state.values()})

    cfg2 = tiny_cfg(tmp_path, teacher, distill_iters=10, beta_decay_iters=2, adam_warmup_iters=2)  # (all distill)
    cfg2.run.out_dir = str(tmp_path / "resumed")
    cfg2.run.seed_checkpoint = str(slim)
    r2 = StudentRunner(cfg2, resume=True, clips=clips(), quiet=True)
    assert r2.iteration == 3 and r2.adam_warmup_left == 2 and not r2.ppo.opt.state
    w0 = weights(r2)
    disc0 = {k: v.clone() for k, v in r2.amp.disc.state_dict().items()}
    rows = [r2.iterate() for _ in range(2)]
    assert [row["adam_warmup"] for row in rows] == [1, 1]
    for k, v in weights(r2).items():  # two iterations of updates, no weight moved ...
        assert torch.equal(v, w0[k]), k
    for k, v in r2.amp.disc.state_dict().items():
        if "norm" not in k:
            assert torch.equal(v, disc0[k]), k
    per_iter = cfg2.ppo.epochs * cfg2.ppo.minibatches
    assert adam_steps(r2.ppo.opt) == [2 * per_iter]  # ... while Adam's moments saw every minibatch
    assert all(float(st["exp_avg_sq"].abs().sum()) > 0 for st in r2.ppo.opt.state.values())
    assert all(g["lr"] == cfg2.amp.lr for g in r2.amp.opt.param_groups)  # the discriminator's lr is restored
    row = r2.iterate()
    assert row["adam_warmup"] == 0 and r2.ppo.lr == cfg2.ppo.lr
    assert any(not torch.equal(v, w0[k]) for k, v in weights(r2).items())  # now it learns
    # a full checkpoint (optimiser states in it) resumes without a warm-up
    r2.save_checkpoint()
    r3 = StudentRunner(cfg2, resume=True, clips=clips(), quiet=True)
    assert r3.adam_warmup_left == 0 and adam_steps(r3.ppo.opt) == [3 * per_iter]


def test_resume_widens_the_actor_when_asked_and_acts_as_before(tmp_path):
    from physhmr.training.student import StudentRunner

    teacher = make_teacher_checkpoint(tmp_path / "t.pt")
    r = StudentRunner(tiny_cfg(tmp_path, teacher, distill_iters=3, beta_decay_iters=2), clips=clips(), quiet=True)
    for _ in range(3):
        r.iterate()
    slim = r.save_slim(tmp_path / "seed" / "checkpoint.pt")
    x = torch.randn(16, obs_spec.STUDENT.size) * 2
    with torch.no_grad():
        a0 = r.model.act_mean(x)

    def cfg_wide(out: str, **student):
        c = tiny_cfg(tmp_path, teacher, distill_iters=10, beta_decay_iters=2, adam_warmup_iters=1, **student)
        c.ppo.actor_hidden = [96]
        c.run.out_dir, c.run.seed_checkpoint = str(tmp_path / out), str(slim)
        return c

    with pytest.raises(ValueError, match=r"actor has hidden layers \[64\], the config's ppo.actor_hidden is \[96\] "
                                         r"\(set student.widen_actor"):
        StudentRunner(cfg_wide("refused"), resume=True, clips=clips(), quiet=True)
    c = cfg_wide("wide", widen_actor=True)
    r2 = StudentRunner(c, resume=True, clips=clips(), quiet=True)
    assert r2.iteration == 3 and r2.adam_warmup_left == 1 and r2.model.actor[0].weight.shape == (96, r2.model.actor[0].weight.shape[1])
    with torch.no_grad():
        torch.testing.assert_close(r2.model.act_mean(x), a0, rtol=0, atol=1e-5)  # widened, the same actions
    for _ in range(2):
        r2.iterate()
    with torch.no_grad():
        assert not torch.allclose(r2.model.act_mean(x), a0, atol=1e-5)  # and it trains
    r2.save_checkpoint()
    r3 = StudentRunner(c, resume=True, clips=clips(), quiet=True)  # its own checkpoint is wide: loaded as it is
    assert r3.adam_warmup_left == 0 and r3.ppo.opt.state and r3.iteration == 5
    with torch.no_grad():
        torch.testing.assert_close(r3.model.act_mean(x), r2.model.act_mean(x), rtol=0, atol=0)


def test_ppo_lr_anneal_is_linear_between_its_steps_and_checked():
    from physhmr.training.student import ppo_lr_at

    cfg = load_config(None, {"student": {"ppo_lr": 2e-5}}, cls=StudentConfig)
    assert ppo_lr_at(10**9, cfg) == 2e-5  # (off by default)
    cfg = load_config(None, {"student": {"ppo_lr": 2e-5, "ppo_lr_anneal": [1000, 3000], "ppo_lr_final": 4e-6}},
                      cls=StudentConfig)
    got = [ppo_lr_at(s, cfg) for s in (0, 1000, 2000, 2500, 3000, 10**9)]
    np.testing.assert_allclose(got, [2e-5, 2e-5, 1.2e-5, 8e-6, 4e-6, 4e-6], rtol=1e-12)
    for bad, msg in (([3000, 1000], "from_steps < to_steps"), ([5], "expected \\[from_steps, to_steps\\]"),
                     (["a", "b"], "expected \\[from_steps, to_steps\\]")):
        cfg.student.ppo_lr_anneal = bad
        with pytest.raises(ValueError, match=msg):
            ppo_lr_at(0, cfg)
    cfg.student.ppo_lr_anneal, cfg.student.ppo_lr_final = [0, 10], -1e-5
    with pytest.raises(ValueError, match="ppo_lr_final"):
        ppo_lr_at(0, cfg)


def test_the_runner_anneals_ppos_learning_rate_and_stops_at_zero(tmp_path):
    from physhmr.training.student import StudentRunner

    teacher = make_teacher_checkpoint(tmp_path / "t.pt")
    per = 8 * 4  # horizon x envs: steps per iteration; PPO from iteration 3 (2 distilling, 1 critic warm-up)
    cfg = tiny_cfg(tmp_path, teacher, ppo_lr=2e-5, ppo_lr_anneal=[3 * per, 5 * per], ppo_lr_final=0.0)
    cfg.ppo.desired_kl = 0.0  # (as configs/student.toml: no KL-adaptive learning rate on top)
    r = StudentRunner(cfg, clips=clips(), quiet=True)
    lrs = []
    for _ in range(5):
        r.iterate()
        lrs.append(r.ppo.lr)
    np.testing.assert_allclose(lrs[2:], [2e-5, 2e-5, 1e-5], rtol=1e-12)  # warm-up, PPO at ppo_lr, half-way
    w = {k: v.clone() for k, v in r.model.state_dict().items() if "norm" not in k}
    r.iterate()
    assert r.ppo.lr == 0.0
    for k, v in r.model.state_dict().items():  # annealed to 0: the weights stay where the anneal left them
        if "norm" not in k:
            assert torch.equal(v, w[k]), k
    bad = tiny_cfg(tmp_path, teacher, ppo_lr_anneal=[5, 1])
    with pytest.raises(ValueError, match="ppo_lr_anneal"):
        StudentRunner(bad, clips=clips(), quiet=True)


def test_kept_snapshots_average_into_a_bundle(tmp_path):
    import json

    from physhmr.runtime.cli import main as cli_main
    from physhmr.training.student import StudentRunner, average_checkpoints, run_snapshots

    teacher = make_teacher_checkpoint(tmp_path / "t.pt")
    cfg = tiny_cfg(tmp_path, teacher, distill_iters=6, beta_decay_iters=2)
    cfg.run.keep_checkpoints = True
    r = StudentRunner(cfg, clips=clips(), quiet=True)
    steps = []
    for _ in range(3):
        r.iterate()
        r.save_checkpoint()
        steps.append(r.steps)
    snaps = run_snapshots(cfg.run.out_dir)
    assert [int(p.stem) for p in snaps] == steps and run_snapshots(cfg.run.out_dir, steps[1]) == snaps[1:]
    cks = [torch.load(p, weights_only=False) for p in snaps]
    assert all("optim" not in ck for ck in cks)
    avg = average_checkpoints(cks[1:])
    w = "actor.0.weight"
    assert not torch.equal(cks[1]["model"][w], cks[2]["model"][w])
    assert torch.allclose(avg["model"][w], (cks[1]["model"][w] + cks[2]["model"][w]) / 2, atol=1e-7)
    assert torch.equal(avg["model"]["obs_norm.mean"], cks[2]["model"]["obs_norm.mean"])  # the last one's
    assert avg["average_of"] == steps[1:] and avg["steps"] == steps[2]
    out = tmp_path / "avg_bundle"
    assert cli_main(["export", "student", "--run", cfg.run.out_dir, "--out", str(out),
                     "--average-from", str(steps[1] / 1e6)]) == 0
    man = json.loads((out / "manifest.json").read_text())
    assert man["metrics"]["weights_averaged_over_steps"] == steps[1:]
    assert torch.equal(torch.load(out / "checkpoint.pt", weights_only=False)["model"][w], avg["model"][w])
    with pytest.raises(SystemExit, match="no snapshots"):
        cli_main(["export", "student", "--run", cfg.run.out_dir, "--out", str(out), "--average-from", "1000"])
    with pytest.raises(ValueError, match="no checkpoints"):
        average_checkpoints([])
    # --average: named checkpoint files (a weight soup, e.g. a bundle's and a continuation's), the last one's
    # normalisers; the manifest names the sources
    soup = tmp_path / "soup_bundle"
    assert cli_main(["export", "student", "--out", str(soup), "--average", str(snaps[0]), str(snaps[2])]) == 0
    ck = torch.load(soup / "checkpoint.pt", weights_only=False)
    assert torch.allclose(ck["model"][w], (cks[0]["model"][w] + cks[2]["model"][w]) / 2, atol=1e-7)
    assert torch.equal(ck["model"]["obs_norm.mean"], cks[2]["model"]["obs_norm.mean"])
    man = json.loads((soup / "manifest.json").read_text())
    assert man["metrics"]["weights_averaged_from"] == [str(snaps[0]), str(snaps[2])]
    assert man["metrics"]["weights_averaged_over_steps"] == [steps[0], steps[2]]
    with pytest.raises(SystemExit, match="not both"):
        cli_main(["export", "student", "--out", str(soup), "--average", str(snaps[0]), "--average-from", "0"])
    with pytest.raises(SystemExit, match="not found"):
        cli_main(["export", "student", "--out", str(soup), "--average", str(snaps[0]), str(tmp_path / "nope.pt")])


@needs_encoder
def test_bench_track_and_v2a_rows(tmp_path):
    """The harness's physics rows run the runtime's policies on synthetic streams; the visual checks
    (F_t zeroed, rays from another clip) change what the student does."""
    import shutil

    from _runtime_helpers import make_student_bundle, make_teacher_bundle
    from physhmr.policies.bundle import write_manifest
    from physhmr.training import bench_quality as B
    from physhmr.training.synthetic import Noise

    student = make_student_bundle(tmp_path / "student")  # a linear student policy with the real encoder
    shutil.copy2(ENCODER / "encoder.onnx", student / "encoder.onnx")
    write_manifest(student, "student", "absolute", {"policy": "policy.onnx", "encoder": "encoder.onnx"},
                   {"policy": ["student"]})
    teacher = make_teacher_bundle(tmp_path / "teacher")
    ctx = B.Context(30.0, None, None, teacher, student)
    clips = [("walk", procedural.walk(2.0).slice(0, 40)), ("wave", procedural.wave(2.0).slice(0, 40))]
    methods = ["track", "v2a", "v2a-nofeat", "v2a-shuffle"]
    rows, ms = B.run_synthetic(clips, methods, ctx, camera_seed=3, noise=Noise(enabled=False))
    assert {r["method"] for r in rows} == {"gt", *methods} and len(rows) == 2 * 5
    by = {(r["clip"], r["method"]): r for r in rows}
    for (clip, m), r in by.items():
        assert np.isfinite(r["mpjpe"]) and np.isfinite(r["fs"]) and r["resets"] >= 0, (clip, m)
    assert by[("wave", "v2a")]["mpjpe"] != by[("wave", "v2a-shuffle")]["mpjpe"]
    assert by[("walk", "v2a")]["mpjpe"] != by[("walk", "v2a-nofeat")]["mpjpe"]
    summary = B.summarise(rows)
    assert [s["method"] for s in summary] == ["gt", *methods] and "mpjpe_all" in summary[1]
    assert "resets" in B.write_outputs(summary, rows, tmp_path / "bq", "test").read_text()
    assert all(r["moving_starts"] == 0 for r in rows)  # start_velocity 0 (the Context's default): none
    # the runtime's moving start: the walker's start at rest is re-placed with Kin's velocities, the waver's not
    ctx2 = B.Context(30.0, None, None, teacher, student, reset_balance_speed=0.4, reset_velocity=0.5, start_velocity=1.0)
    rows2, _ = B.run_synthetic(clips, ["track"], ctx2, camera_seed=3, noise=Noise(enabled=False))
    by2 = {(r["clip"], r["method"]): r for r in rows2}
    assert by2[("walk", "track")]["moving_starts"] == 1 and by2[("wave", "track")]["moving_starts"] == 0
    assert by2[("walk", "track")]["mpjpe"] != by[("walk", "track")]["mpjpe"]


def test_runtime_refuses_an_ablation_bundle_the_harness_runs(tmp_path):
    """A "root3d" student (Table 3 ablation) names its guidance in the manifest: the runtime (rays only)
    refuses it with the field named; the harness's v2a row accepts it."""
    from _runtime_helpers import make_student_bundle
    from physhmr.policies.bundle import BundleError, write_manifest
    from physhmr.runtime.stages import StudentPolicy
    from physhmr.sim.observations import GUIDANCE_MODES

    b = make_student_bundle(tmp_path / "s")
    write_manifest(b, "student", "absolute", {"policy": "policy.onnx", "encoder": "encoder.onnx"},
                   {"policy": ["student"]}, extra={"guidance": "root3d"})
    with pytest.raises(BundleError, match="'guidance' is 'root3d'"):
        StudentPolicy(b)
    assert StudentPolicy(b, guidance=GUIDANCE_MODES).guidance == "root3d"
    write_manifest(b, "student", "absolute", {"policy": "policy.onnx", "encoder": "encoder.onnx"},
                   {"policy": ["student"]})
    assert StudentPolicy(b).guidance == "rays"  # bundles before the field: pixel-as-ray


def test_config_base_chain(tmp_path):
    (tmp_path / "a.toml").write_text('base = "b.toml"\n[student]\nguidance = "none"\n')
    (tmp_path / "b.toml").write_text('[student]\nguidance = "rays"\ndistill_iters = 7\n')
    cfg = load_config(tmp_path / "a.toml", cls=StudentConfig)
    assert cfg.student.guidance == "none" and cfg.student.distill_iters == 7  # the variant wins over its base
    (tmp_path / "b.toml").write_text('base = "a.toml"\n')
    with pytest.raises(ValueError, match="circular"):
        load_config(tmp_path / "a.toml", cls=StudentConfig)
    (tmp_path / "c.toml").write_text('base = "missing.toml"\n')
    with pytest.raises(FileNotFoundError, match="missing.toml"):
        load_config(tmp_path / "c.toml", cls=StudentConfig)


def test_log_rows_keep_the_files_columns_and_new_ones_extend_it(tmp_path):
    import csv

    from physhmr.training.runner import RunnerBase

    class LogOnly(RunnerBase):  # the log writer alone; the abstract training hooks are never called
        state_dict = load_checkpoint = iterate = None

    r = LogOnly()
    r.rank, r.out = 0, tmp_path
    r.write_log({"iteration": 1, "a": 1.0})
    r.write_log({"iteration": 2, "b": 5.0, "a": 2.0})  # a new column extends the header, never shifts the row
    r.write_log({"iteration": 3, "a": 3.0})
    rows = list(csv.DictReader(open(tmp_path / "log.csv")))
    assert rows == [{"iteration": "1", "a": "1.0", "b": ""}, {"iteration": "2", "a": "2.0", "b": "5.0"},
                    {"iteration": "3", "a": "3.0", "b": ""}]
    assert not list(tmp_path.glob("*.tmp"))


def test_committed_default_bundle_is_the_runtimes_default():
    from physhmr.runtime.stages import DEFAULT_STUDENT, StudentPolicy, find_bundles

    if not (DEFAULT_STUDENT / "manifest.json").is_file():
        pytest.skip("policies/default not exported yet")
    assert find_bundles(None, None)[0] == DEFAULT_STUDENT
    p = StudentPolicy(DEFAULT_STUDENT)
    t = p.targets_from_obs(np.zeros((1, obs_spec.STUDENT.size), np.float32))
    assert t.shape == (sk.NUM_HINGES,) and np.isfinite(t).all()
    assert p.bundle.manifest["data"]["licence"] == "CC BY-NC 4.0" and p.bundle.manifest["training"]["steps"] > 0
    assert (DEFAULT_STUDENT / "checkpoint.pt").stat().st_size < 20e6


@pytest.mark.parametrize("folder", sorted(p.parent for p in (REPO / "policies").glob("*/manifest.json")
                                           if json.loads(p.read_text()).get("kind") == "student"), ids=lambda p: p.name)
def test_every_committed_student_bundle_loads_runs_and_carries_the_licence(folder):
    from physhmr.runtime.stages import StudentPolicy

    p = StudentPolicy(folder)
    t = p.targets_from_obs(np.zeros((1, obs_spec.STUDENT.size), np.float32))
    assert t.shape == (sk.NUM_HINGES,) and np.isfinite(t).all()
    assert p.bundle.manifest["data"]["licence"] == "CC BY-NC 4.0" and p.bundle.manifest["training"]["steps"] > 0
    assert "CC BY-NC 4.0" in (folder / "README.md").read_text()
    ck = folder / "checkpoint.pt"
    assert ck.is_file() and ck.stat().st_size < 20e6  # the slim resume point, not a full one
    assert "optim" not in torch.load(ck, map_location="cpu", weights_only=False)


# ----------------------------------------------------------------------------- distillation replay


def test_steps_to_failure_counts_within_one_episode():
    from physhmr.training.student import steps_to_failure

    term = np.zeros((6, 3), bool)
    done = np.zeros((6, 3), bool)
    term[3, 0] = done[3, 0] = True  # env 0: fails at tick 3; its next episode times out at tick 5
    done[5, 0] = True
    done[1, 1] = True  # env 1: times out at tick 1; the next episode fails at tick 4
    term[4, 1] = done[4, 1] = True  # env 2: runs past the data
    s = steps_to_failure(term, done)
    assert s[:, 0].tolist() == [3, 2, 1, 0, -1, -1]
    assert s[:, 1].tolist() == [-1, -1, 2, 1, 0, -1]
    assert s[:, 2].tolist() == [-1] * 6
    with pytest.raises(ValueError, match="must be done"):
        steps_to_failure(term, np.zeros_like(done))
    with pytest.raises(ValueError, match="same"):
        steps_to_failure(term, done[:5])


def test_distill_replay_is_first_in_first_out_and_resumes_its_newest():
    from physhmr.training.student import DistillReplay

    r = DistillReplay(4, obs_dim=2, act_dim=1)
    with pytest.raises(ValueError, match="empty"):
        r.sample(1, torch.Generator())
    rows = torch.arange(6, dtype=torch.float32)
    r.add(torch.stack([rows, -rows], 1)[:3], rows[:3, None])
    r.add(torch.stack([rows, -rows], 1)[3:], rows[3:, None])
    assert r.n == 4 and r.added == 6
    obs, tgt = r.sample(200, torch.Generator().manual_seed(0))
    assert set(tgt[:, 0].tolist()) == {2.0, 3.0, 4.0, 5.0} and torch.equal(obs[:, 0], tgt[:, 0])
    d = r.state_dict()
    assert d["targets"][:, 0].tolist() == [2.0, 3.0, 4.0, 5.0]  # oldest first
    small = DistillReplay(3, obs_dim=2, act_dim=1)
    small.load_state_dict(d)
    assert small.n == 3 and small.state_dict()["targets"][:, 0].tolist() == [3.0, 4.0, 5.0] and small.added == 6
    with pytest.raises(ValueError, match="does not fit"):
        DistillReplay(4, obs_dim=3, act_dim=1).load_state_dict(d)
    with pytest.raises(ValueError, match="size"):
        DistillReplay(0)


def test_the_runner_replays_the_states_before_a_failure_and_resumes_them(tmp_path):
    from physhmr.training.student import StudentRunner, slim_checkpoint

    teacher = make_teacher_checkpoint(tmp_path / "t.pt")
    per = 8 * 4
    cfg = tiny_cfg(tmp_path, teacher, termination_distance=0.3, replay_size=10_000, prefail_ticks=4)
    r = StudentRunner(cfg, clips=clips(), quiet=True)
    rows = [r.iterate() for _ in range(4)]
    assert np.isnan(rows[0]["distill/prefail_share"])  # the first rollout waits for the second's flags
    shares = [row["distill/prefail_share"] for row in rows[1:]]
    assert r.replay.n == round(sum(shares) * per) > 0  # exactly the states labelled pre-failure
    assert all(0 <= s <= 1 for s in shares) and any(0 < s < 1 for s in shares)
    assert np.isfinite(rows[-1]["distill/rmse_prefail_rad"])
    assert any(np.isfinite(row["distill/rmse_other_rad"]) for row in rows[1:])
    assert np.isfinite(rows[-1]["distill/replay_loss"]) and "distill/replay_loss" not in rows[1]
    r.save_checkpoint()
    ck = torch.load(r.checkpoint_path, weights_only=False)
    assert len(ck["replay"]["obs"]) == r.replay.n and "replay" not in slim_checkpoint(ck)
    r2 = StudentRunner(cfg, resume=True, clips=clips(), quiet=True)
    assert torch.equal(r2.replay.state_dict()["obs"], r.replay.state_dict()["obs"])
    every = tiny_cfg(tmp_path / "b", teacher, replay_size=10_000, replay_all_states=True)
    rb = StudentRunner(every, clips=clips(), quiet=True)
    for _ in range(3):
        rb.iterate()
    assert rb.replay.n == 3 * per
    for bad in (0, 9):  # 1 .. ppo.horizon
        with pytest.raises(ValueError, match="prefail_ticks"):
            StudentRunner(tiny_cfg(tmp_path / "c", teacher, prefail_ticks=bad), clips=clips(), quiet=True)


def test_the_replays_loss_is_what_changes_the_update(tmp_path):
    from physhmr.training.student import StudentRunner

    teacher = make_teacher_checkpoint(tmp_path / "t.pt")

    def weights(name, **kw):
        r = StudentRunner(tiny_cfg(tmp_path / name, teacher, replay_all_states=True, **kw), clips=clips(),
                          quiet=True)
        for _ in range(3):
            r.iterate()
        return r.model.state_dict()

    off, zero, on = weights("off"), weights("zero", replay_size=64, replay_coef=0.0), \
        weights("on", replay_size=64, replay_coef=1.0)
    w = "actor.0.weight"
    assert torch.equal(off[w], zero[w])  # a replay at weight 0 leaves the run bit-identical
    assert not torch.equal(off[w], on[w])
