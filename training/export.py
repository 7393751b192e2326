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
