"""The causal encoder: ONNX export with explicit state, stepping == whole sequence, the runtime wrapper."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("onnx")

from physhmr.runtime.encoder import ENCODER_INPUT_DIM, CausalEncoder, encoder_input  # noqa: E402
from physhmr.runtime import synthetic_view as sv  # noqa: E402
from physhmr.sim import procedural  # noqa: E402
from physhmr.sim import skeleton as sk  # noqa: E402
from physhmr.training.encoder import EncoderNet, export_bundle, export_onnx  # noqa: E402


@pytest.fixture(scope="module")
def net_and_onnx(tmp_path_factory):
    torch.manual_seed(0)
    net = EncoderNet(hidden=32, layers=2)
    with torch.no_grad():
        net.mu.normal_()
        net.sd.uniform_(0.5, 2.0)
    path = export_onnx(net, tmp_path_factory.mktemp("enc") / "encoder.onnx", {"steps": 0})
    return net, path


def _inputs(T=40):
    clip = procedural.wave(T / 30.0)
    K = sv.intrinsics_matrix(640, 480, 60.0)
    cam = sv.camera_from_placement(4.0, 1.3, 0.2, 5.0, clip.root_pos[0, :2])
    v = sv.view_sites(clip.site_pos, K, cam, (640, 480))
    found = np.ones(len(clip), bool)
    found[10:13] = False
    return encoder_input(v.landmarks_px, v.confidence, v.world, K, np.full(len(clip), 1 / 30), found)


def test_encoder_input_layout():
    x = _inputs()
    assert x.shape[1] == ENCODER_INPUT_DIM and x.dtype == np.float32
    assert (x[10:13] == 0).all()  # no person: all zeros
    assert np.allclose(x[0, 117:], [1.0, 1.0])  # Δt in frames, found flag
    kp = x[0, :38].reshape(19, 2)
    assert np.abs(kp).max() <= 0.5 + 1e-6  # box-normalised, centred
    assert np.allclose(x[0, 38:57], 0.99)


def test_frame_by_frame_stepping_equals_the_whole_sequence(net_and_onnx):
    net, path = net_and_onnx
    x = _inputs()
    enc = CausalEncoder(path)
    steps = [enc.step_input(x[t]) for t in range(len(x))]
    seq = enc.run_sequence(x)
    f_step = np.array([s.feature for s in steps])
    assert np.abs(f_step - seq["feature"]).max() < 1e-5
    assert np.abs(np.array([s.local_rot.reshape(-1) for s in steps]) - seq["local_rot"]).max() < 1e-5
    assert np.abs(np.array([s.root_rot_next for s in steps]) - seq["root_rot_next"]).max() < 1e-5
    # and equals torch
    with torch.no_grad():
        f, rn, r, lr, h = net(torch.from_numpy(x)[None], net.zero_state(1))
    assert np.abs(f[0].numpy() - seq["feature"]).max() < 1e-4
    assert np.abs(h.numpy() - enc.h).max() < 1e-4
    # reset: the state is explicit, a fresh run starts from zero again
    enc.reset()
    assert np.abs(enc.step_input(x[0]).feature - steps[0].feature).max() < 1e-6


def test_bundle_manifest_and_refusals(net_and_onnx, tmp_path):
    net, _ = net_and_onnx
    from physhmr.policies.bundle import load_bundle
    from physhmr.training.encoder import EncoderConfig, EncoderTrainer  # noqa: F401

    class _T:  # the fields export_bundle reads from a trainer
        pass

    ck = tmp_path / "ck.pt"
    torch.save({"model": net.state_dict(), "opt": None, "step": 3,
                "config": {**EncoderConfig().__dict__, "hidden": 32, "layers": 2}, "val_names": []}, ck)
    out = export_bundle(ck, tmp_path / "bundle")
    b = load_bundle(out, kind="encoder")
    assert b.manifest["encoder"]["input_dim"] == ENCODER_INPUT_DIM
    assert "CC BY-NC 4.0" in (out / "LICENSE.md").read_text()
    assert CausalEncoder(out).hidden == 32
    with pytest.raises(FileNotFoundError, match="encoder model not found"):
        CausalEncoder(tmp_path / "nothing")


def test_encoder_speed_one_core(net_and_onnx, tmp_path):
    torch.manual_seed(0)
    path = export_onnx(EncoderNet(hidden=192, layers=1), tmp_path / "e.onnx", {})
    enc = CausalEncoder(path, threads=1)
    x = _inputs(60)
    import time

    for t in range(10):
        enc.step_input(x[t])
    t0 = time.perf_counter()
    for t in range(len(x)):
        enc.step_input(x[t])
    ms = (time.perf_counter() - t0) / len(x) * 1e3
    assert ms < 3.0, ms  # the target is 1 ms; shared CI cores get 3x headroom


def _student_with_encoder(folder, onnx_path):
    """A student bundle (tests/_runtime_helpers) carrying ``onnx_path`` as its encoder copy."""
    import json
    import shutil

    from physhmr.policies.bundle import sha256_file

    from _runtime_helpers import make_student_bundle

    folder = make_student_bundle(folder)
    shutil.copyfile(onnx_path, folder / "encoder.onnx")
    man = json.loads((folder / "manifest.json").read_text())
    man["files"]["encoder"]["sha256"] = sha256_file(folder / "encoder.onnx")
    (folder / "manifest.json").write_text(json.dumps(man))
    return folder


def test_refit_local_head_changes_only_the_joint_rotations(tmp_path):
    """The refit (session 24: the library's joint conventions moved after the encoder was trained) fits the
    local-rotation rows of the head to new targets and leaves F_t, the root outputs and the state bit for bit
    as they were -- in torch, in the exported bundle, and in the student bundle given the new copy; a student
    whose copy is another encoder is refused."""
    from physhmr.policies.bundle import load_bundle
    from physhmr.sim.motion import MotionLibrary
    from physhmr.training.encoder import (EncoderConfig, outputs_equal, refit_bundle, refit_local_head,
                                          replace_student_encoder)

    torch.manual_seed(0)
    net = EncoderNet(hidden=16, layers=1)
    x = np.stack([_inputs(30) for _ in range(3)])
    with torch.no_grad():
        f, rn, r, lr, h = net(torch.from_numpy(x), net.zero_state(3))
    # targets: root as the net says, joint rotations a different linear read-out of F_t (a moved convention)
    A = np.random.default_rng(0).normal(0, 0.3, (f.shape[-1], lr.shape[-1])).astype(np.float32)
    y = np.concatenate([rn.numpy(), r.numpy(), f.numpy() @ A + lr.numpy()], -1)
    res = refit_local_head(net, {"x": x, "y": y}, ridge=1e-6, warm=0)
    assert res["after_deg"].max() < 0.5 < res["before_deg"].mean()
    with torch.no_grad():
        f2, rn2, r2, lr2, h2 = net(torch.from_numpy(x), net.zero_state(3))
    for a, b in ((f, f2), (rn, rn2), (r, r2), (h, h2)):
        assert torch.equal(a, b)
    assert np.abs(lr2.numpy() - y[..., 12:]).max() < 1e-2

    # the whole path on a library this test makes: bundle exported, a student's copy replaced, another refused
    lib = MotionLibrary([_named(procedural.wave(2.0, frequency=1.0 + 0.2 * i), f"wave_{i}") for i in range(6)])
    lib_path = lib.save(tmp_path / "lib.npz")
    split = tmp_path / "split.txt"
    split.write_text("wave_5\n")
    torch.manual_seed(1)
    net0 = EncoderNet(hidden=16, layers=1)
    ck = tmp_path / "enc" / "checkpoint.pt"
    ck.parent.mkdir()
    cfg = {**EncoderConfig().__dict__, "hidden": 16, "layers": 1, "window": 30, "val_windows": 2, "val_fraction": 0.5}
    torch.save({"model": net0.state_dict(), "opt": None, "step": 5, "config": cfg, "val_names": []}, ck)
    export_bundle(ck, ck.parent)
    same = _student_with_encoder(tmp_path / "student_same", ck.parent / "encoder.onnx")
    torch.manual_seed(2)
    other = _student_with_encoder(tmp_path / "student_other",
                                  export_onnx(EncoderNet(hidden=16, layers=1), tmp_path / "other.onnx", {"steps": 0}))
    before = (same / "encoder.onnx").read_bytes()
    rec = refit_bundle(ck, tmp_path / "refit", lib_path, split, windows=6, seed=3, students=[same])
    assert set(rec["joint_median_deg_after"]) == set(sk.JOINT_BODIES)
    b = load_bundle(tmp_path / "refit", kind="encoder")
    assert b.manifest["refit"]["windows"] == 6 and "val/local_deg" in b.manifest["metrics"]
    assert (same / "encoder.onnx").read_bytes() != before  # replaced ...
    assert load_bundle(same, kind="student").manifest["encoder"]["refit"]["seed"] == 3  # ... and recorded
    probe = x[:1]
    assert all(v == 0.0 for v in outputs_equal(ck.parent / "encoder.onnx", same / "encoder.onnx", probe).values())
    assert outputs_equal(ck.parent / "encoder.onnx", same / "encoder.onnx", probe, names=("local_rot",))["local_rot"] > 0
    with pytest.raises(ValueError, match="changes what the student reads"):
        replace_student_encoder(other, tmp_path / "refit" / "encoder.onnx", probe, rec)


def _named(clip, name):
    import dataclasses

    return dataclasses.replace(clip, name=name, meta={**clip.meta, "content": "wave"})
