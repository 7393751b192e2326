"""Export a trained policy to an ONNX bundle: normaliser + actor + deterministic head in one graph,
with the deployment contract in ``metadata_props`` and in ``manifest.json``.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch
from torch import nn

from physhmr.policies.bundle import write_manifest
from physhmr.sim import obs_spec, skeleton as sk
from physhmr.sim.physics_spec import PHYSICS_SPEC

DATA_LICENCE = {
    "name": "Bandai-Namco-Research-Motiondataset (subset)",
    "licence": "CC BY-NC 4.0",
    "note": "Weights trained on this data inherit its non-commercial restriction.",
}


class DeterministicPolicy(nn.Module):
    """obs (B, D) float32 -> actions (B, 69) = clamp(actor(norm(obs)), -1, 1)."""

    def __init__(self, model):
        super().__init__()
        self.norm = model.obs_norm
        self.actor = model.actor

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return torch.clamp(self.actor(self.norm(obs)), -1.0, 1.0)


def contract(kind: str, action_mode: str, obs_group: str, action_multiplier: float, residual_base: str) -> dict:
    return {
        "physhmr/kind": kind,
        "physhmr/obs_group": obs_group,
        "physhmr/obs_spec_version": str(obs_spec.OBS_SPEC_VERSION),
        "physhmr/obs_spec_hash": obs_spec.spec_hash(),
        "physhmr/obs_names": json.dumps(obs_spec.GROUPS[obs_group].names()),
        "physhmr/physics_spec_version": str(PHYSICS_SPEC.version),
        "physhmr/joint_names": json.dumps(list(sk.HINGE_NAMES)),
        "physhmr/kp": json.dumps(sk.HINGE_KP.tolist()),
        "physhmr/kd": json.dumps(sk.HINGE_KD.tolist()),
        "physhmr/action_mode": action_mode,
        "physhmr/action_scale": json.dumps((action_multiplier * sk.ACTION_SCALE).tolist()),
        "physhmr/action_offset": json.dumps(sk.ACTION_OFFSET.tolist()),
        "physhmr/residual_base": residual_base,
        "physhmr/dt": repr(PHYSICS_SPEC.control_dt),
    }


def export_onnx(model, path: str | Path, obs_dim: int, metadata: dict[str, str]) -> Path:
    import onnx
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    net = DeterministicPolicy(model).eval()
    dummy = torch.zeros(1, obs_dim)
    torch.onnx.export(net, (dummy,), str(path), input_names=["obs"], output_names=["actions"],
                      dynamic_axes={"obs": {0: "batch"}, "actions": {0: "batch"}}, opset_version=17,
                      dynamo=False)
    m = onnx.load(str(path))
    for k, v in metadata.items():
        p = m.metadata_props.add()
        p.key, p.value = k, str(v)
    onnx.save(m, str(path))
    return path


def export_teacher_bundle(model, folder: str | Path, cfg, steps: int, metrics: dict | None = None,
                          train_clips: list[str] | None = None) -> Path:
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    meta = contract("teacher", "residual", "teacher", cfg.env.action_scale, cfg.env.residual_base)
    export_onnx(model, folder / "policy.onnx", obs_spec.TEACHER.size, meta)
    extra = {
        "residual": {"base": cfg.env.residual_base, "multiplier": cfg.env.action_scale,
                     "scale_effective": (cfg.env.action_scale * sk.ACTION_SCALE).tolist()},
        "reward": dict(vars(cfg.reward)),
        "training": {"steps": int(steps), "algorithm": "PPO", "config": cfg.to_dict(),
                     "train_clips": len(train_clips) if train_clips is not None else None},
        "data": DATA_LICENCE,
        "metrics": metrics or {},
    }
    write_manifest(folder, "teacher", "residual", {"policy": "policy.onnx"}, {"policy": ["teacher"]}, extra=extra)
    return folder


def onnx_parity(model, path: str | Path, obs_dim: int, n: int = 64, seed: int = 0) -> float:
    """Max |torch - onnxruntime| over random inputs (the export test's figure)."""
    import onnxruntime as ort
    rng = np.random.default_rng(seed)
    x = (rng.normal(size=(n, obs_dim)) * 3).astype(np.float32)
    with torch.no_grad():
        want = DeterministicPolicy(model)(torch.from_numpy(x)).numpy()
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    got = sess.run(None, {"obs": x})[0]
    return float(np.abs(got - want).max())


STUDENT_README = """# policies/default — the visual-to-action student (V2A)

- `encoder.onnx`: the causal encoder (a copy of `policies/encoder/encoder.onnx`, hash in the
  manifest) that turns BlazePose keypoint streams into F_t and τ̄_{t+1}.
- `policy.onnx`: the student (kind `student`, absolute actions: target = offset + scale·a; input the
  540-value `student` observation group: self obs, F_t, Δτ, 12 pixel-as-ray displacements and their
  confidences; normaliser inside the graph).  The runtime's `v2a` mode (and `auto`) loads this folder
  by default.
- `manifest.json`: the contract (spec versions, joint order, action mapping, file hashes) plus the
  training config, reward weights, steps, the teacher it was distilled from and metrics.
- `checkpoint.pt`: a slim resumable checkpoint (weights, normalisers, discriminator, counters, RNG; no
  optimiser state): `physhmr train student --config CONFIG --resume`, with a config whose
  `run.seed_checkpoint` is this file (for `policies/default`: `configs/student_soup.toml`), continues from
  it.  `train_log.csv`: the run's log.

**Licence of the weights:** trained on the Bandai-Namco-Research-Motiondataset (CC BY-NC 4.0,
Kobayashi et al. 2023), by distillation from a teacher trained on it: the weights inherit its
**non-commercial** restriction and its attribution requirement.  The code of physhmr is Apache-2.0;
these weights are not.  See docs/student.md for what this student reaches and what limits it.
"""


def export_student_bundle(model, folder: str | Path, cfg, steps: int, encoder_dir: str | Path,
                          metrics: dict | None = None, teacher: dict | None = None,
                          train_clips: list[str] | None = None) -> Path:
    """Write the student bundle (encoder.onnx + policy.onnx + manifest.json + README.md) to ``folder``."""
    import shutil

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    enc = Path(encoder_dir)
    enc_onnx = enc / "encoder.onnx" if enc.is_dir() else enc
    if not enc_onnx.is_file():
        raise FileNotFoundError(f"encoder model not found: {enc_onnx} (student.encoder)")
    if enc_onnx.resolve() != (folder / "encoder.onnx").resolve():
        shutil.copy2(enc_onnx, folder / "encoder.onnx")
    enc_manifest = {}
    if (enc_onnx.parent / "manifest.json").is_file():
        enc_manifest = json.loads((enc_onnx.parent / "manifest.json").read_text())
    meta = contract("student", "absolute", "student", 1.0, "none")
    export_onnx(model, folder / "policy.onnx", obs_spec.STUDENT.size, meta)
    extra = {
        "inputs_detail": {"student": obs_spec.STUDENT.to_dict()},
        "guidance": cfg.student.guidance,
        "reward": {"imitation": dict(vars(cfg.reward)), "weights": dict(vars(cfg.weights)),
                   "amp": dict(vars(cfg.amp))},
        "training": {"steps": int(steps), "algorithm": "DAgger distillation + PPO (AMP, energy)",
                     "config": cfg.to_dict(), "train_clips": len(train_clips) if train_clips is not None else None,
                     "teacher": teacher or {}},
        "encoder": {"source": str(enc_onnx), "training_steps": enc_manifest.get("training", {}).get("steps"),
                    "metrics": enc_manifest.get("metrics", {})},
        "data": DATA_LICENCE,
        "metrics": metrics or {},
    }
    write_manifest(folder, "student", "absolute", {"policy": "policy.onnx", "encoder": "encoder.onnx"},
                   {"policy": ["student"], "encoder": ["encoder_input_v1"]}, extra=extra)
    (folder / "README.md").write_text(STUDENT_README)
    return folder
