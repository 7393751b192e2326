"""The causal encoder at run time: its per-frame input (one implementation, training uses it too) and an
onnxruntime wrapper that steps the recurrent model one frame at a time with explicit state.

Per-frame input (``ENCODER_INPUT_DIM`` = 119 floats, ``encoder_input``), from BlazePose's 19 landmarks
that the humanoid carries as sites (``sim.skeleton.SITE_BLAZEPOSE`` order):

| slice | what |
|---|---|
| 0:38 | 2D keypoints normalised by their box: (px - box centre) / box side, x y per site |
| 38:57 | keypoint confidences (visibility) |
| 57:114 | world landmarks (hip-centred, camera-aligned, metres), xyz per site |
| 114:117 | box centre on the normalised image plane, K^-1 (cx, cy, 1) x and y, and box side / f |
| 117 | Δt since the previous observation, in frames of 1/30 s |
| 118 | 1 when the frame has a person, else 0 (then everything else is 0) |

The box is the square around the 19 confident keypoints.  The ONNX model (``training/encoder.py``
exports it) has inputs ``x`` (B, T, 119) and ``h0`` (L, B, H) and outputs ``feature`` (B, T, 128 =
``sim.obs_spec.FEATURE_DIM``), ``root_rot_next`` (B, T, 6: the root orientation at t + 1 in the camera
frame, τ̄_{t+1}), ``root_rot`` (B, T, 6: at t), ``local_rot`` (B, T, 23 × 6) and ``h`` (L, B, H); the
input normalisation is inside the graph.  Its metadata (``metadata_props``) names the input version,
dims and hidden size; :class:`CausalEncoder` refuses a model whose metadata disagrees with this module.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from physhmr.sim import obs_spec
from physhmr.sim import skeleton as sk

ENCODER_INPUT_VERSION = 1
ENCODER_INPUT_DIM = 119
NUM_SITES = len(sk.SITE_NAMES)
OUTPUT_NAMES = ("feature", "root_rot_next", "root_rot", "local_rot", "h")
FRAME_DT = 1.0 / 30.0


def encoder_input(landmarks_px: np.ndarray, confidence: np.ndarray, world: np.ndarray, K: np.ndarray,
                  dt: np.ndarray | float, found: np.ndarray | bool, min_confidence: float = 0.5) -> np.ndarray:
    """(..., 119) float32 encoder inputs from BlazePose arrays with leading axes (...):
    landmarks_px (..., 33, 2) undistorted pixels, confidence (..., 33), world (..., 33, 3), K (3, 3) or
    (..., 3, 3), dt (...) seconds since the previous observation, found (...) bool."""
    px = np.asarray(landmarks_px, np.float64)[..., sk.SITE_BLAZEPOSE, :]
    conf = np.asarray(confidence, np.float64)[..., sk.SITE_BLAZEPOSE]
    wl = np.asarray(world, np.float64)[..., sk.SITE_BLAZEPOSE, :]
    lead = px.shape[:-2]
    K = np.broadcast_to(np.asarray(K, np.float64), lead + (3, 3))
    found = np.broadcast_to(np.asarray(found, bool), lead)
    dt = np.broadcast_to(np.asarray(dt, np.float64), lead)
    ok = (conf >= min_confidence) & np.all(np.isfinite(px), -1)
    big = 1e12
    lo = np.where(ok[..., None], px, big).min(-2)
    hi = np.where(ok[..., None], px, -big).max(-2)
    any_ok = ok.any(-1)
    lo = np.where(any_ok[..., None], lo, 0.0)
    hi = np.where(any_ok[..., None], hi, 1.0)
    centre = 0.5 * (lo + hi)
    side = np.maximum((hi - lo).max(-1), 1.0)
    kp = (px - centre[..., None, :]) / side[..., None, None]
    fx, fy, cx, cy = K[..., 0, 0], K[..., 1, 1], K[..., 0, 2], K[..., 1, 2]
    box = np.stack([(centre[..., 0] - cx) / fx, (centre[..., 1] - cy) / fy, side / fx], -1)
    out = np.concatenate([kp.reshape(lead + (2 * NUM_SITES,)), conf, wl.reshape(lead + (3 * NUM_SITES,)), box,
                          (dt / FRAME_DT)[..., None], np.ones(lead + (1,))], -1)
    out = np.where(np.isfinite(out), out, 0.0)
    out = np.where((found & any_ok)[..., None], out, 0.0)
    return out.astype(np.float32)


@dataclass
class EncoderOutput:
    """One frame of the encoder (batch of one)."""

    feature: np.ndarray  # (128,) F_t
    root_rot_next: np.ndarray  # (6,) τ̄_{t+1}, camera frame
    root_rot_cam: np.ndarray  # (6,) root orientation at t, camera frame
    local_rot: np.ndarray  # (23, 6) local joint rotations at t


def read_metadata(path: str | Path) -> dict[str, str]:
    import onnx

    m = onnx.load(str(path), load_external_data=False)
    return {p.key: p.value for p in m.metadata_props}


class CausalEncoder:
    """Steps the exported encoder one frame at a time; the recurrent state is explicit.

    ``path``: ``encoder.onnx`` or a folder holding it.  ``step`` takes one frame's BlazePose arrays;
    ``step_input`` a ready (119,) vector; ``reset`` zeroes the state (a new track).
    """

    def __init__(self, path: str | Path, threads: int = 1):
        import onnxruntime as ort

        path = Path(path)
        if path.is_dir():
            path = path / "encoder.onnx"
        if not path.is_file():
            raise FileNotFoundError(f"encoder model not found: {path}")
        so = ort.SessionOptions()
        so.intra_op_num_threads = threads
        so.inter_op_num_threads = 1
        so.add_session_config_entry("session.intra_op.allow_spinning", "0")
        self.session = ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
        meta = self.session.get_modelmeta().custom_metadata_map
        self.meta = dict(meta)
        need = ("encoder_input_version", "input_dim", "hidden", "layers", "feature_dim")
        missing = [k for k in need if k not in meta]
        if missing:
            raise ValueError(f"{path}: encoder metadata lacks {', '.join(missing)}")
        checks = {"encoder_input_version": ENCODER_INPUT_VERSION, "input_dim": ENCODER_INPUT_DIM,
                  "feature_dim": obs_spec.FEATURE_DIM}
        for k, want in checks.items():
            if int(meta[k]) != want:
                raise ValueError(f"{path}: encoder {k} is {meta[k]}, this runtime needs {want}")
        names = [o.name for o in self.session.get_outputs()]
        if tuple(names) != OUTPUT_NAMES:
            raise ValueError(f"{path}: encoder outputs are {names}, expected {list(OUTPUT_NAMES)}")
        self.path = path
        self.hidden, self.layers = int(meta["hidden"]), int(meta["layers"])
        self.reset()

    def reset(self) -> None:
        self.h = np.zeros((self.layers, 1, self.hidden), np.float32)

    def step_input(self, x: np.ndarray) -> EncoderOutput:
        x = np.asarray(x, np.float32).reshape(1, 1, ENCODER_INPUT_DIM)
        f, rn, r, lr, h = self.session.run(None, {"x": x, "h0": self.h})
        self.h = h
        return EncoderOutput(f[0, 0], rn[0, 0], r[0, 0], lr[0, 0].reshape(sk.NUM_JOINTS, 6))

    def run_sequence(self, x: np.ndarray) -> dict[str, np.ndarray]:
        """Whole sequence (T, 119) from a zero state (does not touch the stepping state)."""
        x = np.asarray(x, np.float32)[None]
        outs = self.session.run(None, {"x": x, "h0": np.zeros((self.layers, 1, self.hidden), np.float32)})
        return {k: v[0] if k != "h" else v for k, v in zip(OUTPUT_NAMES, outs)}

    def step(self, pose_result, K: np.ndarray, dt: float) -> EncoderOutput:
        """One frame from a PoseResult-like object (undistorted landmarks_px, confidence, world, found)."""
        x = encoder_input(pose_result.landmarks_px, pose_result.confidence, pose_result.world, K, dt,
                          bool(pose_result.found))
        return self.step_input(x)

    def describe(self) -> str:
        return f"encoder {self.path} ({json.dumps({k: self.meta[k] for k in sorted(self.meta)})})"
