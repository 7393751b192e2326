"""The causal encoder: a GRU over per-frame keypoint inputs, trained on synthetic streams, exported to ONNX.

Inputs are ``runtime.encoder.encoder_input`` rows (one implementation for training and runtime).
Outputs per frame: the feature F_t (128, ``sim.obs_spec.FEATURE_DIM``; tanh of a linear map of the GRU
state, and what the heads read), the root orientation at t + 1 and at t in the camera frame (6-D), and
the 23 local joint rotations (6-D, auxiliary).  Loss: mean squared error of the 6-D targets (the
heads' outputs are Gram-Schmidt-projected at use, ``sim.rotations.sixd_to_mat``).

Data: windows of the train split's clips (less a validation share, by name, never the test split),
each through ``training.synthetic.make_stream`` with its own camera and noise; dropped frames are
removed from the sequence (the next row carries the Δt), as the runtime never steps on a frame it
did not get.  Training is resumable (``<out>/checkpoint.pt``), logs CSV, stops at a wall-clock budget.
"""

from __future__ import annotations

import csv
import dataclasses
import hashlib
import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import nn

from physhmr.runtime.encoder import ENCODER_INPUT_DIM, ENCODER_INPUT_VERSION, OUTPUT_NAMES
from physhmr.sim import obs_spec
from physhmr.sim import rotations as rot
from physhmr.sim import skeleton as sk
from physhmr.sim.motion import MotionLibrary
from physhmr.sim.tomlconfig import merge_into, read_toml

from .noise_model import NoiseModel
from .synthetic import CameraDistribution, Noise, make_stream

REPO_ROOT = Path(__file__).resolve().parent.parent
OUT_DIM = 6 + 6 + sk.NUM_JOINTS * 6
IDENTITY_6D = np.array([1.0, 0.0, 0.0, 0.0, 1.0, 0.0], np.float32)


@dataclass
class EncoderConfig:
    """Encoder model and training options (``configs/encoder.toml``: ``[encoder]``)."""

    library: str = "data/bandai_lib.npz"
    """Motion library (npz), relative to the repo root or absolute."""
    split_file: str = ""
    """Test split list; "" = $PHYSHMR_SHARED/mocap/bandai-namco/test_split.txt."""
    val_fraction: float = 0.1
    """Share of the train split's clips (by name, deterministic) kept for validation (and Kin tuning)."""
    out_dir: str = "runs/encoder"
    hidden: int = 192
    layers: int = 1
    window: int = 90
    """Frames per training window."""
    train_windows: int = 2400
    val_windows: int = 200
    data_seed: int = 1
    """Seed of the synthetic training data (cameras, noise). The benchmark uses a different seed."""
    batch: int = 32
    lr: float = 2e-3
    lr_final: float = 2e-4
    weight_decay: float = 1e-5
    max_steps: int = 6000
    max_minutes: float = 15.0
    """Wall-clock budget of one run (it checkpoints and stops; --resume continues)."""
    eval_every: int = 250
    threads: int = 1
    w_root: float = 1.0
    w_root_next: float = 1.0
    w_local: float = 1.0

    @classmethod
    def load(cls, path: str | Path | None, overrides: dict | None = None) -> "EncoderConfig":
        cfg = cls()
        if path is not None:
            merge_into(cfg, read_toml(path, "encoder", what="encoder config"), f"{path}: encoder")
        merge_into(cfg, (overrides or {}).get("encoder", {}), "overrides: encoder")
        return cfg


class EncoderNet(nn.Module):
    """Normalise -> Linear+SiLU -> GRU -> F_t = tanh(Linear) -> heads (root next, root, local)."""

    def __init__(self, hidden: int = 192, layers: int = 1, in_dim: int = ENCODER_INPUT_DIM,
                 feature: int = obs_spec.FEATURE_DIM):
        super().__init__()
        self.hidden, self.layers = hidden, layers
        self.register_buffer("mu", torch.zeros(in_dim))
        self.register_buffer("sd", torch.ones(in_dim))
        self.inp = nn.Sequential(nn.Linear(in_dim, hidden), nn.SiLU())
        self.gru = nn.GRU(hidden, hidden, layers, batch_first=True)
        self.feat = nn.Sequential(nn.Linear(hidden, feature), nn.Tanh())
        self.head = nn.Linear(feature, OUT_DIM)
        with torch.no_grad():
            self.head.weight.mul_(0.1)
            self.head.bias.copy_(torch.from_numpy(np.tile(IDENTITY_6D, OUT_DIM // 6)))

    def forward(self, x: torch.Tensor, h0: torch.Tensor):
        z = self.inp((x - self.mu) / self.sd)
        o, h = self.gru(z, h0)
        f = self.feat(o)
        y = self.head(f)
        return f, y[..., 0:6], y[..., 6:12], y[..., 12:], h

    def zero_state(self, batch: int) -> torch.Tensor:
        return torch.zeros(self.layers, batch, self.hidden)


# ----------------------------------------------------------------------------------- data


def split_names(lib: MotionLibrary, split_file: Path, val_fraction: float) -> tuple[list[str], list[str], list[str]]:
    """(train, val, test) clip names: test from the split file; val a hashed share of the rest."""
    train, test = lib.split_names(split_file)
    val = [n for n in train if int(hashlib.sha1(n.encode()).hexdigest(), 16) % 1000 < 1000 * val_fraction]
    return [n for n in train if n not in set(val)], val, test


def build_windows(lib: MotionLibrary, names: list[str], count: int, window: int, seed: int,
                  noise: Noise | None = None, desc: str = "windows") -> dict[str, np.ndarray]:
    """``count`` synthetic windows: x (N, W, 119), root (N, W, 6), root_next, local (N, W, 138)."""
    from tqdm import tqdm

    rng = np.random.default_rng(seed)
    noise = noise or Noise(model=NoiseModel.load())
    cams = CameraDistribution()
    clips = [lib[n] for n in names]
    frames = np.array([c.num_frames for c in clips], float)
    p = frames / frames.sum()
    X = np.zeros((count, window, ENCODER_INPUT_DIM), np.float32)
    Y = np.zeros((count, window, OUT_DIM), np.float32)
    extra = window // 8 + 4
    for i in tqdm(range(count), desc=desc, unit="win", mininterval=2.0):
        c = clips[rng.choice(len(clips), p=p)]
        n = min(c.num_frames, window + extra)
        s0 = int(rng.integers(0, c.num_frames - n + 1))
        sub = c.slice(s0, s0 + n)
        st = make_stream(sub, rng, cams, noise, estimate_camera_pose=False)
        keep = np.nonzero(st.received)[0][:window]
        x = st.encoder_inputs()[keep]
        y = np.concatenate([st.root_rot_next_cam, st.root_rot_cam, st.local_rot], -1)[keep]
        X[i, :len(keep)] = x
        Y[i, :len(keep)] = y
        if len(keep) < window:  # short clip: repeat the last frame (rare)
            X[i, len(keep):] = x[-1]
            Y[i, len(keep):] = y[-1]
    return {"x": X, "y": Y}


def rotation_metrics(net: "EncoderNet", data: dict[str, np.ndarray], warm: int = 10, prefix: str = "val/") -> dict[str, float]:
    """Mean geodesic errors (degrees) of the root (t + 1, t) and local rotations on windows ``data``
    (``warm``: the GRU's first frames of each window left out).  Leaves ``net`` in eval mode."""
    net.eval()
    with torch.no_grad():
        x = torch.from_numpy(data["x"])
        _, rn, r, lr, _ = net(x, net.zero_state(x.shape[0]))
    y = data["y"]
    return {
        f"{prefix}root_next_deg": float(_rot_err_deg(rn.numpy()[:, warm:], y[:, warm:, 0:6]).mean()),
        f"{prefix}root_deg": float(_rot_err_deg(r.numpy()[:, warm:], y[:, warm:, 6:12]).mean()),
        f"{prefix}local_deg": float(_rot_err_deg(lr.numpy()[:, warm:].reshape(-1, 6), y[:, warm:, 12:].reshape(-1, 6)).mean()),
    }


def _rot_err_deg(pred6: np.ndarray, true6: np.ndarray) -> np.ndarray:
    Rp = rot.sixd_to_mat(pred6.astype(np.float64))
    Rt = rot.sixd_to_mat(true6.astype(np.float64))
    c = (np.einsum("...ij,...ij->...", Rp, Rt) - 1.0) / 2.0
    return np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))


# -------------------------------------------------------------------------------- trainer


class EncoderTrainer:
    """Owns data, model, optimiser, checkpoints and the log (resumable)."""

    def __init__(self, cfg: EncoderConfig, resume: bool = False):
        import os

        torch.set_num_threads(cfg.threads)
        self.cfg = cfg
        self.out = _resolve(cfg.out_dir)
        self.out.mkdir(parents=True, exist_ok=True)
        self.ckpt_path = self.out / "checkpoint.pt"
        self.log_path = self.out / "log.csv"
        lib = MotionLibrary.load(_resolve(cfg.library))
        split = Path(cfg.split_file) if cfg.split_file else \
            Path(os.environ.get("PHYSHMR_SHARED", str(REPO_ROOT.parent / "shared"))) / "mocap/bandai-namco/test_split.txt"
        if not split.is_file():
            raise FileNotFoundError(f"test split file not found: {split} (set PHYSHMR_SHARED or encoder.split_file)")
        self.train_names, self.val_names, self.test_names = split_names(lib, split, cfg.val_fraction)
        data_path = self.out / f"data_seed{cfg.data_seed}_w{cfg.window}_n{cfg.train_windows}.npz"
        if data_path.is_file():
            z = np.load(data_path)
            self.train_data = {"x": z["x"], "y": z["y"]}
            self.val_data = {"x": z["vx"], "y": z["vy"]}
        else:
            self.train_data = build_windows(lib, self.train_names, cfg.train_windows, cfg.window, cfg.data_seed, desc="train")
            self.val_data = build_windows(lib, self.val_names, cfg.val_windows, cfg.window, cfg.data_seed + 1000, desc="val")
            np.savez(data_path, x=self.train_data["x"], y=self.train_data["y"], vx=self.val_data["x"], vy=self.val_data["y"])
        self.model = EncoderNet(cfg.hidden, cfg.layers)
        x = self.train_data["x"].reshape(-1, ENCODER_INPUT_DIM)
        self.model.mu.copy_(torch.from_numpy(x.mean(0)))
        self.model.sd.copy_(torch.from_numpy(np.maximum(x.std(0), 1e-3)))
        self.opt = torch.optim.AdamW(self.model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
        self.step = 0
        self.best_val = math.inf
        self.rng = np.random.default_rng(cfg.data_seed + 7)
        src = self.ckpt_path if self.ckpt_path.is_file() else REPO_ROOT / "policies" / "encoder" / "checkpoint.pt"
        if resume and src.is_file():  # the run's own checkpoint, else the committed bundle's
            ck = torch.load(src, map_location="cpu", weights_only=False)
            print(f"resuming from {src} (step {ck['step']})")
            self.model.load_state_dict(ck["model"])
            if ck.get("opt"):
                self.opt.load_state_dict(ck["opt"])
            self.step, self.best_val = ck["step"], ck.get("best_val", math.inf)
            self.rng = np.random.default_rng(cfg.data_seed + 7 + self.step)

    def _loss(self, x: torch.Tensor, y: torch.Tensor):
        _, rn, r, lr, _ = self.model(x, self.model.zero_state(x.shape[0]))
        c = self.cfg
        l_next = ((rn - y[..., 0:6]) ** 2).mean()
        l_root = ((r - y[..., 6:12]) ** 2).mean()
        l_local = ((lr - y[..., 12:]) ** 2).mean()
        return c.w_root_next * l_next + c.w_root * l_root + c.w_local * l_local, (l_next, l_root, l_local)

    def evaluate(self) -> dict[str, float]:
        out = rotation_metrics(self.model, self.val_data)
        self.model.train()
        return out

    def save(self) -> None:
        tmp = self.ckpt_path.with_suffix(".tmp")
        torch.save({"model": self.model.state_dict(), "opt": self.opt.state_dict(), "step": self.step,
                    "best_val": self.best_val, "config": dataclasses.asdict(self.cfg),
                    "val_names": self.val_names}, tmp)
        tmp.replace(self.ckpt_path)

    def train(self) -> dict[str, float]:
        cfg = self.cfg
        t0 = time.monotonic()
        N = self.train_data["x"].shape[0]
        new_log = not self.log_path.is_file()
        row: dict[str, float] = {}
        with open(self.log_path, "a", newline="") as fh:
            w = None
            while self.step < cfg.max_steps and (time.monotonic() - t0) < 60 * cfg.max_minutes:
                frac = self.step / max(cfg.max_steps, 1)
                lr = cfg.lr_final + 0.5 * (cfg.lr - cfg.lr_final) * (1 + math.cos(math.pi * frac))
                for g in self.opt.param_groups:
                    g["lr"] = lr
                idx = self.rng.integers(0, N, cfg.batch)
                x = torch.from_numpy(self.train_data["x"][idx])
                y = torch.from_numpy(self.train_data["y"][idx])
                loss, parts = self._loss(x, y)
                self.opt.zero_grad()
                loss.backward()
                nn.utils.clip_grad_norm_(self.model.parameters(), 1.0)
                self.opt.step()
                self.step += 1
                if self.step % cfg.eval_every == 0 or self.step == cfg.max_steps:
                    row = {"step": self.step, "minutes": (time.monotonic() - t0) / 60, "lr": lr,
                           "loss": float(loss), "loss/root_next": float(parts[0]), "loss/root": float(parts[1]),
                           "loss/local": float(parts[2]), **self.evaluate()}
                    self.best_val = min(self.best_val, row["val/root_deg"] + row["val/local_deg"])
                    if w is None:
                        w = csv.DictWriter(fh, fieldnames=list(row))
                        if new_log:
                            w.writeheader()
                    w.writerow(row)
                    fh.flush()
                    print(json.dumps({k: round(v, 4) if isinstance(v, float) else v for k, v in row.items()}), flush=True)
                    self.save()
        self.save()
        return row


def local_rot_error_by_joint(pred6: np.ndarray, true6: np.ndarray) -> np.ndarray:
    """(23,) median geodesic error (degrees) per joint of local rotations (..., 138) in 6-D."""
    e = _rot_err_deg(pred6.reshape(-1, sk.NUM_JOINTS, 6), true6.reshape(-1, sk.NUM_JOINTS, 6))
    return np.median(e, axis=0)


def refit_local_head(net: EncoderNet, data: dict[str, np.ndarray], ridge: float = 1e-3, warm: int = 10,
                     val: dict[str, np.ndarray] | None = None) -> dict:
    """Re-fit the local-rotation rows of ``net``'s output head (in place) to ``data``'s targets by ridge
    least squares on the frozen network's features F_t -- the head is linear in F_t and the training loss
    is the 6-D squared error, so this is that loss's minimiser over those rows (up to the small ridge).
    Every other output (F_t, τ̄_{t+1}, the root orientation, the state) is left bit for bit as it was, so a
    policy trained on them sees the same inputs; only Kin's joint rotations change.  Used when the motion library's joint
    conventions moved after the encoder was trained (session 24: the retargeting's stiff spine).
    ``warm``: the GRU's first frames of each window are left out.  Returns per-joint median errors (deg)
    before and after on ``val`` (default ``data``)."""
    net.eval()
    local = slice(12, OUT_DIM)

    def features(d):
        with torch.no_grad():
            f, _, _, lr, _ = net(torch.from_numpy(d["x"]), net.zero_state(d["x"].shape[0]))
        return f.numpy()[:, warm:].reshape(-1, f.shape[-1]).astype(np.float64), lr.numpy()[:, warm:], d["y"][:, warm:, 12:]

    F, _, Y = features(data)
    Y = Y.reshape(-1, Y.shape[-1]).astype(np.float64)
    A = np.concatenate([F, np.ones((len(F), 1))], 1)
    reg = ridge * len(A) * np.eye(A.shape[1])
    reg[-1, -1] = 0.0  # the bias is not shrunk
    W = np.linalg.solve(A.T @ A + reg, A.T @ Y)  # (129, 138)
    vd = val if val is not None else data
    _, before, Yv = features(vd)
    with torch.no_grad():
        net.head.weight[local] = torch.from_numpy(W[:-1].T.astype(np.float32))
        net.head.bias[local] = torch.from_numpy(W[-1].astype(np.float32))
    _, after, _ = features(vd)
    return {"before_deg": local_rot_error_by_joint(before, Yv), "after_deg": local_rot_error_by_joint(after, Yv),
            "frames": int(len(F)), "ridge": ridge}


PRESERVED_OUTPUTS = ("feature", "root_rot_next", "root_rot", "h")
"""What a local-head refit leaves unchanged: all a student policy reads of the encoder."""


def outputs_equal(a: str | Path, b: str | Path, x: np.ndarray, names=PRESERVED_OUTPUTS) -> dict[str, float]:
    """Largest absolute difference per named output of two encoder ONNX files (``CausalEncoder``, which checks
    their metadata) on the windows ``x`` (B, T, 119), each run from a zero state."""
    from physhmr.runtime.encoder import CausalEncoder

    ea, eb = CausalEncoder(a), CausalEncoder(b)
    worst = dict.fromkeys(names, 0.0)
    for w in np.asarray(x, np.float32):
        ra, rb = ea.run_sequence(w), eb.run_sequence(w)
        for n in names:
            worst[n] = max(worst[n], float(np.abs(ra[n] - rb[n]).max()))
    return worst


def changed_outputs(a: str | Path, b: str | Path, x: np.ndarray) -> dict[str, float]:
    """Of ``PRESERVED_OUTPUTS``, those that differ at all between encoders ``a`` and ``b`` on ``x`` (empty: the
    swap is invisible to a student)."""
    return {k: v for k, v in outputs_equal(a, b, x).items() if v != 0.0}


def replace_student_encoder(student: str | Path, encoder_onnx: str | Path, probe_x: np.ndarray, record: dict) -> Path:
    """Put ``encoder_onnx`` into the student bundle ``student`` in place of its copy -- only when every
    output the student reads (``PRESERVED_OUTPUTS``) is bit for bit the old copy's on ``probe_x``; the
    manifest's sha256 and its ``encoder`` block (``record`` under "refit") follow.  Raises ValueError naming
    the output that differs otherwise (that would need the student re-trained)."""
    import shutil

    from physhmr.policies.bundle import load_bundle, sha256_file

    folder = Path(student)
    b = load_bundle(folder, kind="student")
    old = b.path("encoder")
    bad = changed_outputs(old, encoder_onnx, probe_x)
    if bad:
        raise ValueError(f"{folder}: the new encoder changes what the student reads ({bad}); re-train the student instead")
    shutil.copyfile(encoder_onnx, old)
    man_path = folder / "manifest.json"
    man = json.loads(man_path.read_text())
    key = next(k for k, v in man["files"].items() if Path(v["path"]).name == old.name)
    man["files"][key]["sha256"] = sha256_file(old)
    man.setdefault("encoder", {})["refit"] = record
    man_path.write_text(json.dumps(man, indent=2) + "\n")
    load_bundle(folder, kind="student")  # the manifest checks out
    return folder


def refit_bundle(checkpoint: str | Path, out: str | Path, library: str | Path, split_file: str | Path,
                 windows: int = 3000, seed: int = 24, ridge: float = 1e-3, students=()) -> dict:
    """``refit_local_head`` on ``windows`` fresh synthetic windows of ``library``'s train split (validated on
    its hashed validation share), exported as an encoder bundle at ``out`` with the refit recorded in the
    manifest; each of ``students`` gets the new encoder in place of its copy (``replace_student_encoder``).
    Returns the record (per-joint median errors before and after, validation means before and after)."""
    ck = torch.load(_resolve(checkpoint), map_location="cpu", weights_only=False)
    cfg = EncoderConfig(**ck["config"])
    net = EncoderNet(cfg.hidden, cfg.layers)
    net.load_state_dict(ck["model"])
    lib = MotionLibrary.load(_resolve(library))
    train, val, _ = split_names(lib, Path(split_file), cfg.val_fraction)
    data = build_windows(lib, train, windows, cfg.window, seed, desc="refit windows")
    vdata = build_windows(lib, val, cfg.val_windows, cfg.window, seed + 1000, desc="validation windows")
    before = rotation_metrics(net, vdata)
    res = refit_local_head(net, data, ridge=ridge, val=vdata)
    after = rotation_metrics(net, vdata)
    record = {"what": "local-rotation head re-fitted (ridge least squares on the frozen F_t); F_t, root outputs unchanged",
              "library": str(library), "windows": windows, "seed": seed, "ridge": ridge, "frames": res["frames"],
              "val_before": before, "val_after": after,
              "joint_median_deg_before": {b: round(float(v), 2) for b, v in zip(sk.JOINT_BODIES, res["before_deg"])},
              "joint_median_deg_after": {b: round(float(v), 2) for b, v in zip(sk.JOINT_BODIES, res["after_deg"])}}
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    src_onnx = _resolve(checkpoint).parent / "encoder.onnx"
    old_bytes = src_onnx.read_bytes() if src_onnx.is_file() else None  # out may be the checkpoint's own bundle
    tmp = out / "checkpoint.refit.tmp"
    torch.save({"model": net.state_dict(), "opt": None, "step": ck["step"], "config": ck["config"],
                "val_names": ck.get("val_names", [])}, tmp)
    export_bundle(tmp, out, metrics=after, extra={"refit": record})
    tmp.unlink()
    probe = vdata["x"][:4]
    if old_bytes is not None:  # the refit must leave what a student reads as it was
        prev = out / "encoder.before_refit.tmp"
        prev.write_bytes(old_bytes)
        try:
            bad = changed_outputs(prev, out / "encoder.onnx", probe)
        finally:
            prev.unlink()
        if bad:
            raise RuntimeError(f"refit changed outputs a student reads: {bad}")
    for s in students:
        replace_student_encoder(s, out / "encoder.onnx", probe, record)
    return record


def _resolve(p: str | Path) -> Path:
    p = Path(p)
    return p if p.is_absolute() else REPO_ROOT / p


# --------------------------------------------------------------------------------- export


class _OnnxWrapper(nn.Module):
    def __init__(self, net: EncoderNet):
        super().__init__()
        self.net = net

    def forward(self, x, h0):
        return self.net(x, h0)


def export_onnx(net: EncoderNet, path: str | Path, metadata: dict) -> Path:
    import onnx

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    net = net.eval()
    x = torch.zeros(1, 4, ENCODER_INPUT_DIM)
    h0 = net.zero_state(1)
    import warnings

    with warnings.catch_warnings():  # the tracer's notes on GRU shapes: h0 is an explicit input
        warnings.simplefilter("ignore")
        torch.onnx.export(_OnnxWrapper(net), (x, h0), str(path), input_names=["x", "h0"], output_names=list(OUTPUT_NAMES),
                          dynamic_axes={"x": {0: "batch", 1: "time"}, "h0": {1: "batch"},
                                        **{k: {0: "batch", 1: "time"} for k in OUTPUT_NAMES[:-1]}, "h": {1: "batch"}},
                          opset_version=17, dynamo=False)
    m = onnx.load(str(path))
    meta = {"encoder_input_version": ENCODER_INPUT_VERSION, "input_dim": ENCODER_INPUT_DIM, "hidden": net.hidden,
            "layers": net.layers, "feature_dim": obs_spec.FEATURE_DIM, **metadata}
    for k, v in meta.items():
        p = m.metadata_props.add()
        p.key, p.value = k, str(v)
    onnx.save(m, str(path))
    return path


LICENCE_NOTE = """# Licence of these weights

`encoder.onnx` and `checkpoint.pt` were trained on synthetic keypoint streams rendered from the
Bandai-Namco Research Motion dataset (retargeted to the humanoid), which is licensed CC BY-NC 4.0
(https://creativecommons.org/licenses/by-nc/4.0/). The weights are a derivative: non-commercial use
only, with attribution to Bandai Namco Research Inc. The code that produced them is Apache-2.0.
"""


def export_bundle(trainer_or_ckpt, out: str | Path, metrics: dict | None = None, extra: dict | None = None) -> Path:
    """policies/encoder/: encoder.onnx + manifest.json + LICENSE.md + a small resumable checkpoint.pt."""
    from physhmr.policies.bundle import write_manifest

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    if isinstance(trainer_or_ckpt, EncoderTrainer):
        tr = trainer_or_ckpt
        net, step, cfg, val_names = tr.model, tr.step, tr.cfg, tr.val_names
        opt_state = tr.opt.state_dict()
    else:
        ck = torch.load(trainer_or_ckpt, map_location="cpu", weights_only=False)
        cfg = EncoderConfig(**ck["config"])
        net = EncoderNet(cfg.hidden, cfg.layers)
        net.load_state_dict(ck["model"])
        step, val_names, opt_state = ck["step"], ck.get("val_names", []), ck.get("opt")
    export_onnx(net, out / "encoder.onnx", {"steps": step, "data": "bandai-namco (CC BY-NC 4.0), synthetic streams"})
    torch.save({"model": net.state_dict(), "opt": opt_state, "step": step, "config": dataclasses.asdict(cfg),
                "val_names": val_names}, out / "checkpoint.pt")
    (out / "LICENSE.md").write_text(LICENCE_NOTE)
    write_manifest(out, "encoder", "absolute", {"encoder": "encoder.onnx"}, {"encoder": [f"encoder_input_v{ENCODER_INPUT_VERSION}"]},
                   extra={"encoder": {"input_dim": ENCODER_INPUT_DIM, "hidden": net.hidden, "layers": net.layers,
                                      "feature_dim": obs_spec.FEATURE_DIM, "outputs": list(OUTPUT_NAMES)},
                          "training": {"steps": step, "config": dataclasses.asdict(cfg)},
                          "data": {"name": "Bandai-Namco Research Motion dataset (retargeted)", "licence": "CC BY-NC 4.0"},
                          "metrics": metrics or {}, **(extra or {})})
    return out


def last_val_metrics(log: str | Path) -> dict[str, float]:
    """The last row's ``val/*`` values of a training log (empty when there is no log)."""
    log = Path(log)
    if not log.is_file():
        return {}
    rows = list(csv.DictReader(open(log, newline="")))
    return {k: float(v) for k, v in rows[-1].items() if k.startswith("val/")} if rows else {}


def plot_log(log: str | Path, out: str | Path) -> Path:
    """Loss and validation rotation errors against steps (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = list(csv.DictReader(open(log, newline="")))
    if not rows:
        raise ValueError(f"{log}: empty training log")
    step = [float(r["step"]) for r in rows]
    fig, ax = plt.subplots(1, 2, figsize=(10, 3.6))
    for k in ("loss", "loss/root_next", "loss/root", "loss/local"):
        ax[0].semilogy(step, [float(r[k]) for r in rows], label=k)
    ax[0].set_xlabel("step"), ax[0].legend(), ax[0].set_title("training loss (6-D MSE)")
    for k in ("val/root_next_deg", "val/root_deg", "val/local_deg"):
        ax[1].plot(step, [float(r[k]) for r in rows], label=k)
    ax[1].set_xlabel("step"), ax[1].set_ylabel("degrees"), ax[1].legend(), ax[1].set_title("validation rotation error")
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out
