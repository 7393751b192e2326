"""Runtime outputs: BVH / SMPL export round trips, the VMC stream, the demo, the CLI."""

from __future__ import annotations

import socket
import struct

import numpy as np
import pytest

from physhmr.runtime.pipeline import Pipeline, PipelineConfig
from physhmr.runtime.recording import load_recording
from physhmr.sim import procedural
from physhmr.sim import skeleton as sk

from _runtime_helpers import synthetic


@pytest.fixture(scope="module")
def run_npz(tmp_path_factory):
    """A kinematic run of a random motion (every joint moves, the root turns)."""
    clip = procedural.random_motion(seed=5, duration=1.0)
    opened, _ = synthetic(clip)
    path = tmp_path_factory.mktemp("run") / "run.npz"
    Pipeline(opened, PipelineConfig(mode="kinematic", record=str(path), progress=False)).run()
    return path


def test_export_smpl_fk_reproduces_sim_bodies(run_npz, tmp_path):
    from physhmr.runtime.export import export_smpl, smpl_fk
    out = export_smpl(run_npz, tmp_path / "run.smpl.npz")
    z = np.load(out)
    assert z["poses"].shape == (31, 72) and z["trans"].shape == (31, 3)
    assert float(z["mocap_framerate"]) == 30.0 and str(z["gender"]) == "neutral"
    rec = load_recording(run_npz)
    err = np.linalg.norm(smpl_fk(z["poses"], z["trans"]) - rec["body_pos"], axis=-1)
    assert err.max() < 1e-3
    # Y-up: the standing pelvis is high on SMPL's y axis
    assert (z["trans"][:, 1] + (-0.2233) > 0.5).all()


def test_export_bvh_reimports_to_the_same_joints(run_npz, tmp_path):
    from physhmr.runtime.export import export_bvh
    from physhmr.sim.bvh import read_bvh
    out = export_bvh(run_npz, tmp_path / "run.bvh")
    m = read_bvh(out)
    pos, _ = m.fk(units="cm", up="y")
    rec = load_recording(run_npz)
    order = [m.index(n) for n in sk.BODY_NAMES]
    err = np.linalg.norm(pos[:, order] - rec["body_pos"], axis=-1)
    assert m.num_frames == len(rec) and abs(m.fps - 30.0) < 1e-4
    assert err.max() < 1e-3


def _parse_osc(data: bytes) -> list[tuple[str, list]]:
    """An independent minimal OSC 1.0 bundle parser (strings, int32, float32)."""
    def string(b, i):
        j = b.index(b"\0", i)
        return b[i:j].decode(), (j + 4) & ~3
    assert data[:8] == b"#bundle\0"
    i, out = 16, []
    while i < len(data):
        (n,) = struct.unpack(">i", data[i:i + 4])
        msg = data[i + 4:i + 4 + n]
        i += 4 + n
        addr, k = string(msg, 0)
        tags, k = string(msg, k)
        args = []
        for t in tags[1:]:
            if t == "s":
                v, k = string(msg, k)
            else:
                v = struct.unpack(">i" if t == "i" else ">f", msg[k:k + 4])[0]
                k += 4
            args.append(v)
        out.append((addr, args))
    return out


def test_vmc_stream_over_loopback():
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.settimeout(5.0)
    port = rx.getsockname()[1]
    clip = procedural.wave(0.5)
    opened, _ = synthetic(clip)
    s = Pipeline(opened, PipelineConfig(mode="kinematic", vmc=f"127.0.0.1:{port}", progress=False)).run()
    packets = []
    try:
        while len(packets) < s.ticks:
            packets.append(rx.recv(65536))
    except socket.timeout:
        pass
    rx.close()
    assert len(packets) >= s.ticks - 1  # loopback UDP: all arrive in practice
    msgs = _parse_osc(packets[-1])
    addrs = [a for a, _ in msgs]
    assert addrs[:3] == ["/VMC/Ext/OK", "/VMC/Ext/T", "/VMC/Ext/Root/Pos"]
    bones = {args[0]: args[1:] for a, args in msgs if a == "/VMC/Ext/Bone/Pos"}
    assert len(bones) == 22 and {"Hips", "LeftUpperArm", "RightLowerLeg", "Head"} <= set(bones)
    # Hips: the pelvis in Unity axes (x right = -our y, y up = our z, z forward = our x)
    pelvis = clip.root_pos[-1]
    np.testing.assert_allclose(bones["Hips"][:3], [-pelvis[1], pelvis[2], pelvis[0]], atol=1e-4)
    q = np.array(bones["RightUpperArm"][3:])
    assert abs(np.linalg.norm(q) - 1) < 1e-4


def test_demo_end_to_end(tmp_path):
    import cv2

    from physhmr.runtime.cli import main
    rc = main(["demo", "--out", str(tmp_path / "demo"), "--motion", "wave", "--seconds", "1.0", "--no-progress"])
    assert rc == 0
    d = tmp_path / "demo"
    cap = cv2.VideoCapture(str(d / "wave.mp4"))
    n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
    ok, img = cap.read()
    cap.release()
    assert ok and n == 31 and img.shape[1] > img.shape[0]  # input beside the avatar
    report = (d / "report.md").read_text()
    assert "| wave |" in report
    rec = load_recording(d / "wave.npz")
    assert len(rec) == 31 and rec["person"].all()


def test_cli_registration_and_errors(tmp_path, capsys):
    from physhmr.runtime.cli import build_parser, main
    p = build_parser()
    sub = next(a for a in p._actions if a.dest == "command")
    assert {"run", "demo", "export"} <= set(sub.choices)
    export = sub.choices["export"]._physhmr_group
    assert {"bvh", "smpl", "teacher"} <= set(export.choices)
    assert main(["run", "--source", str(tmp_path / "missing.mp4"), "--no-progress"]) == 2
    assert "unknown source" in capsys.readouterr().err
    assert main(["export", "bvh", str(tmp_path / "none.npz")]) == 2
    assert "recording not found" in capsys.readouterr().err


def test_runtime_never_imports_torch(tmp_path):
    """The loop, its outputs and the CLI run without torch (onnxruntime only)."""
    import subprocess
    import sys
    code = (
        "import sys, physhmr.runtime.pipeline, physhmr.runtime.run_cli, physhmr.runtime.export, "
        "physhmr.runtime.vmc, physhmr.runtime.outputs\n"
        "sys.path.insert(0, 'tests')\n"
        "from _runtime_helpers import synthetic\n"
        "from physhmr.sim import procedural\n"
        "from physhmr.runtime.pipeline import Pipeline, PipelineConfig\n"
        f"cfg = PipelineConfig(mode='kinematic', record={str(tmp_path / 'r.npz')!r}, progress=False)\n"
        "Pipeline(synthetic(procedural.wave(0.3))[0], cfg).run()\n"
        "print(sorted(m for m in ('torch', 'tensorflow') if m in sys.modules))")
    from pathlib import Path
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                         cwd=Path(__file__).resolve().parents[1])
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip().splitlines()[-1] == "[]"


def test_overlay_without_gl_still_written(tmp_path, monkeypatch):
    """No offscreen GL context: the overlay keeps the input side, the run goes on."""
    import cv2

    from physhmr.runtime import render

    def no_gl(*a, **kw):
        raise render.RenderError("offscreen rendering unavailable with MUJOCO_GL='egl': no device")
    monkeypatch.setattr(render, "AvatarRenderer", no_gl)
    clip = procedural.wave(0.5)
    opened, _ = synthetic(clip)
    s = Pipeline(opened, PipelineConfig(mode="kinematic", out=str(tmp_path / "o.mp4"), progress=False)).run()
    cap = cv2.VideoCapture(str(tmp_path / "o.mp4"))
    n, w = int(cap.get(cv2.CAP_PROP_FRAME_COUNT)), int(cap.get(cv2.CAP_PROP_FRAME_WIDTH))
    cap.release()
    assert n == s.ticks == clip.num_frames and w < 640  # the input (640x480 scaled to 360 high) alone
