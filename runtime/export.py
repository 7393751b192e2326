"""``physhmr export bvh|smpl run.npz``: a recorded run as BVH (Blender) or AMASS-style SMPL npz.

SMPL npz (``export_smpl``), AMASS's keys:

* ``poses`` (T, 72): axis-angle, 24 joints in SMPL's joint order (:data:`SMPL_JOINTS`; ours in
  brackets: Spine1 = Torso, Spine2 = Spine, Spine3 = Chest, L_Foot = L_Toe, L_Collar = L_Thorax),
  joint 0 the global root orientation, the others local to their parent, all in SMPL's Y-up axes
  (Z-up → Y-up: ``R_smpl = Cᵀ R C`` with ``v_zup = C v_smpl``, ``C`` = [[0,0,1],[1,0,0],[0,1,0]]);
  a local rotation is our joint's intrinsic x-y-z hinge rotation.
* ``trans`` (T, 3): pelvis − J_pelvis(β = 0), Y-up, metres (:data:`J_PELVIS_SMPL`, SMPL neutral).
* ``betas`` (10,) zeros (the humanoid is zero-shape), ``gender`` "neutral", ``mocap_framerate``,
  ``joint_names``, ``surface_model_type`` "smpl".

FK of that file through DESIGN.md's parent → child offsets (pelvis at ``trans + J_pelvis``)
reproduces the simulated body positions (tested within 1 mm).

BVH (``export_bvh``): our skeleton, Y-up, centimetres, root with 6 channels (see
``sim.retarget.clip_to_bvh``); re-imported through ``sim.bvh`` it gives the same joint positions.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from physhmr.runtime.recording import load_recording
from physhmr.sim import rotations as rot
from physhmr.sim import skeleton as sk
from physhmr.sim.humanoid import HINGE_QPOS, ROOT_POS, ROOT_QUAT

SMPL_JOINTS = ("Pelvis", "L_Hip", "R_Hip", "Spine1", "L_Knee", "R_Knee", "Spine2", "L_Ankle", "R_Ankle",
               "Spine3", "L_Foot", "R_Foot", "Neck", "L_Collar", "R_Collar", "Head", "L_Shoulder",
               "R_Shoulder", "L_Elbow", "R_Elbow", "L_Wrist", "R_Wrist", "L_Hand", "R_Hand")
OURS_FOR_SMPL = {"Spine1": "Torso", "Spine2": "Spine", "Spine3": "Chest", "L_Foot": "L_Toe", "R_Foot": "R_Toe",
                 "L_Collar": "L_Thorax", "R_Collar": "R_Thorax"}
SMPL_TO_BODY = np.array([sk.BODY_INDEX[OURS_FOR_SMPL.get(n, n)] for n in SMPL_JOINTS])
C = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])  # v_zup = C v_smpl
J_PELVIS_SMPL = np.array([-0.00179506, -0.22333345, 0.02821913])
"""Pelvis joint of the neutral SMPL body at β = 0, rest pose (m, SMPL Y-up)."""


class ExportError(ValueError):
    """A recording that cannot be exported (empty, wrong shapes); the message names it."""


def _qpos(path: str | Path) -> tuple[np.ndarray, float, str]:
    rec = load_recording(path)
    if len(rec) == 0:
        raise ExportError(f"{path}: the recording has no ticks")
    q = rec["qpos"]
    if not np.all(np.isfinite(q)):
        raise ExportError(f"{path}: non-finite qpos in the recording")
    return q, rec.fps, Path(path).stem


def smpl_arrays(qpos: np.ndarray, fps: float) -> dict[str, np.ndarray]:
    """AMASS-style arrays from humanoid qpos (T, 76)."""
    T = qpos.shape[0]
    root_R = rot.quat_to_mat(rot.normalize(qpos[:, ROOT_QUAT]))  # (T, 3, 3) Z-up world
    local = rot.quat_to_mat(rot.quat_from_xyz(qpos[:, HINGE_QPOS].reshape(T, sk.NUM_JOINTS, 3)))  # (T, 23, 3, 3)
    R = np.concatenate([root_R[:, None], local], axis=1)  # (T, 24, 3, 3), our body order
    R_smpl = C.T @ R @ C
    aa = rot.quat_to_axis_angle(rot.mat_to_quat(R_smpl))  # (T, 24, 3)
    poses = aa[:, SMPL_TO_BODY].reshape(T, 72)
    trans = qpos[:, ROOT_POS] @ C - J_PELVIS_SMPL  # C^T p as rows
    return {"poses": poses, "trans": trans, "betas": np.zeros(10), "gender": np.array("neutral"),
            "mocap_framerate": np.array(float(fps)), "joint_names": np.array(SMPL_JOINTS),
            "surface_model_type": np.array("smpl")}


def smpl_fk(poses: np.ndarray, trans: np.ndarray) -> np.ndarray:
    """Joint positions (T, 24, 3) in OUR body order and Z-up axes, from AMASS-style poses/trans,
    through DESIGN.md's SMPL Y-up offsets."""
    T = poses.shape[0]
    R_s = rot.quat_to_mat(rot.axis_angle_to_quat(poses.reshape(T, 24, 3)))  # SMPL order
    R = np.empty_like(R_s)
    R[:, SMPL_TO_BODY] = R_s  # back to our order
    pos = np.empty((T, sk.NUM_BODIES, 3))
    glob = np.empty((T, sk.NUM_BODIES, 3, 3))
    for i, b in enumerate(sk.BODY_NAMES):
        p = sk.PARENT_INDEX[i]
        if p < 0:
            glob[:, i] = R[:, i]
            pos[:, i] = trans + J_PELVIS_SMPL
        else:
            glob[:, i] = glob[:, p] @ R[:, i]
            pos[:, i] = pos[:, p] + np.einsum("tij,j->ti", glob[:, p], np.asarray(sk._OFFSETS_SMPL[b]))
    return pos @ C.T  # Y-up -> Z-up


def export_smpl(recording: str | Path, out: str | Path) -> Path:
    q, fps, _ = _qpos(recording)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    with open(out, "wb") as f:
        np.savez(f, **smpl_arrays(q, fps))
    return out


def export_bvh(recording: str | Path, out: str | Path, *, up: str = "y", units: str = "cm") -> Path:
    from physhmr.sim.bvh import write_bvh
    from physhmr.sim.motion import MotionClip
    from physhmr.sim.retarget import clip_to_bvh
    q, fps, name = _qpos(recording)
    clip = MotionClip.from_hinges(name, fps, q[:, ROOT_POS], q[:, ROOT_QUAT], q[:, HINGE_QPOS])
    return write_bvh(out, clip_to_bvh(clip, up=up, units=units))


# ------------------------------------------------------------------------------------- CLI

def _cmd(kind: str):
    def run(args) -> int:
        from physhmr.runtime.cli import CLIError
        from physhmr.runtime.recording import RecordingError
        out = args.out or str(Path(args.recording).with_suffix(".bvh" if kind == "bvh" else ".smpl.npz"))
        try:
            path = export_bvh(args.recording, out) if kind == "bvh" else export_smpl(args.recording, out)
        except (FileNotFoundError, RecordingError, ExportError) as exc:
            raise CLIError(str(exc)) from None
        print(f"wrote {path}")
        return 0
    return run


def register_export(group) -> None:
    b = group.add_parser("bvh", help="a recorded run (run.npz) as BVH of our skeleton (Y-up, cm; opens in Blender)")
    b.add_argument("recording")
    b.add_argument("--out", default=None, help="output .bvh (default: beside the recording)")
    b.set_defaults(func=_cmd("bvh"))
    s = group.add_parser("smpl", help="a recorded run (run.npz) as AMASS-style SMPL npz (poses 72, trans, Y-up)")
    s.add_argument("recording")
    s.add_argument("--out", default=None, help="output .npz (default: RUN.smpl.npz)")
    s.set_defaults(func=_cmd("smpl"))
