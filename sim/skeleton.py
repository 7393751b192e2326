"""The humanoid's one skeleton table (zero-shape neutral SMPL, PHC's "upright start").

Everything about the humanoid's body lives here: names, parents, offsets, geometry, masses,
joint limits, PD gains, torque limits, armature, and the BlazePose-convention keypoint sites.
The MuJoCo model (``humanoid.py``), observations, retargeting and the rigs all read it.

Frames: Z-up, the humanoid faces +x, its left is +y.  DESIGN.md gives SMPL Y-up offsets
(x, y, z); in our frame they are (z, x, y).  Quaternions are (w, x, y, z) (MuJoCo's).

Each non-root body has three hinges about its local x, y, z axes, applied in that order
(intrinsic x-y-z: R_local = Rx(a) @ Ry(b) @ Rz(c)); the pelvis has a free joint and is
never actuated.  Hinge order is body-major: ``HINGE_NAMES = [L_Hip_x, L_Hip_y, L_Hip_z, ...]``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

SKELETON_VERSION = 1


def smpl_to_zup(v) -> np.ndarray:
    """SMPL Y-up vector (x, y, z) -> our Z-up frame (z, x, y)."""
    v = np.asarray(v, dtype=np.float64)
    return v[..., [2, 0, 1]]


def zup_to_smpl(v) -> np.ndarray:
    """Inverse of :func:`smpl_to_zup`: Z-up (x, y, z) -> SMPL Y-up (y, z, x)."""
    v = np.asarray(v, dtype=np.float64)
    return v[..., [1, 2, 0]]


@dataclass(frozen=True)
class Geom:
    """One collision/visual geom of a body, in the body frame.

    kind: "box" (size = half extents, pos = centre), "capsule" (size = (radius,), fromto),
    "sphere" (size = (radius,), pos = centre).
    """

    kind: str
    size: tuple
    pos: tuple = (0.0, 0.0, 0.0)
    fromto: tuple | None = None


@dataclass(frozen=True)
class BodySpec:
    name: str
    parent: str | None
    offset: tuple  # parent joint -> this joint, metres, Z-up
    mass: float
    geom: Geom
    limits_deg: tuple = ((0, 0), (0, 0), (0, 0))  # per hinge x, y, z (lo, hi)
    kp: float = 0.0
    kd: float = 0.0
    torque: float = 0.0


# --- DESIGN.md numbers ------------------------------------------------------------------

_OFFSETS_SMPL = {
    "L_Hip": (0.0695, -0.0914, -0.0068), "L_Knee": (0.0343, -0.3752, -0.0045),
    "L_Ankle": (-0.0136, -0.398, -0.0437), "L_Toe": (0.0264, -0.0558, 0.1193),
    "R_Hip": (-0.0677, -0.0905, -0.0043), "R_Knee": (-0.0383, -0.3826, -0.0089),
    "R_Ankle": (0.0158, -0.3984, -0.0423), "R_Toe": (-0.0254, -0.0481, 0.1233),
    "Torso": (-0.0025, 0.109, -0.0267), "Spine": (0.0055, 0.1352, 0.0011),
    "Chest": (0.0015, 0.0529, 0.0254), "Neck": (-0.0028, 0.2139, -0.0429),
    "Head": (0.0052, 0.065, 0.0513), "L_Thorax": (0.0788, 0.1217, -0.0341),
    "L_Shoulder": (0.091, 0.0305, -0.0089), "L_Elbow": (0.2596, -0.0128, -0.0275),
    "L_Wrist": (0.2492, 0.009, -0.0012), "L_Hand": (0.084, -0.0082, -0.0149),
    "R_Thorax": (-0.0818, 0.1188, -0.0386), "R_Shoulder": (-0.096, 0.0326, -0.0091),
    "R_Elbow": (-0.2537, -0.0133, -0.0214), "R_Wrist": (-0.2553, 0.0078, -0.0056),
    "R_Hand": (-0.0846, -0.0061, -0.0103),
}

BODY_NAMES: tuple[str, ...] = (
    "Pelvis", "L_Hip", "L_Knee", "L_Ankle", "L_Toe", "R_Hip", "R_Knee", "R_Ankle", "R_Toe",
    "Torso", "Spine", "Chest", "Neck", "Head", "L_Thorax", "L_Shoulder", "L_Elbow", "L_Wrist",
    "L_Hand", "R_Thorax", "R_Shoulder", "R_Elbow", "R_Wrist", "R_Hand",
)
_PARENT = {
    "Pelvis": None, "L_Hip": "Pelvis", "L_Knee": "L_Hip", "L_Ankle": "L_Knee", "L_Toe": "L_Ankle",
    "R_Hip": "Pelvis", "R_Knee": "R_Hip", "R_Ankle": "R_Knee", "R_Toe": "R_Ankle",
    "Torso": "Pelvis", "Spine": "Torso", "Chest": "Spine", "Neck": "Chest", "Head": "Neck",
    "L_Thorax": "Chest", "L_Shoulder": "L_Thorax", "L_Elbow": "L_Shoulder", "L_Wrist": "L_Elbow",
    "L_Hand": "L_Wrist", "R_Thorax": "Chest", "R_Shoulder": "R_Thorax", "R_Elbow": "R_Shoulder",
    "R_Wrist": "R_Elbow", "R_Hand": "R_Wrist",
}
# child whose offset a body's limb capsule points to
_LIMB_CHILD = {
    "L_Hip": "L_Knee", "L_Knee": "L_Ankle", "R_Hip": "R_Knee", "R_Knee": "R_Ankle",
    "Torso": "Spine", "Spine": "Chest", "Neck": "Head", "L_Thorax": "L_Shoulder",
    "L_Shoulder": "L_Elbow", "L_Elbow": "L_Wrist", "L_Wrist": "L_Hand", "R_Thorax": "R_Shoulder",
    "R_Shoulder": "R_Elbow", "R_Elbow": "R_Wrist", "R_Wrist": "R_Hand",
}


def _off(name: str) -> np.ndarray:
    return smpl_to_zup(_OFFSETS_SMPL[name]) if name in _OFFSETS_SMPL else np.zeros(3)


def _capsule(name: str, radius: float, shrink: float) -> Geom:
    end = _off(_LIMB_CHILD[name])
    a = end * shrink
    b = end * (1.0 - shrink)
    return Geom("capsule", (radius,), fromto=tuple(np.r_[a, b].round(5)))


def _foot_box(side: str) -> Geom:
    # foot box (DESIGN: 0.0483/0.0464/0.085 in SMPL x/y/z -> Z-up half extents x=.085 y=.0483 z=.0464)
    toe = _off(f"{side}_Toe")
    hx, hy, hz = 0.085, 0.0483, 0.0464
    # the sole sits where the toe box's sole sits: toe joint height - toe half height
    sole = toe[2] - _TOE_HZ
    cx = toe[0] - hx + 0.015
    return Geom("box", (hx, hy, hz), pos=(round(cx, 5), round(toe[1] * 0.5, 5), round(sole + hz, 5)))


_TOE_HZ = 0.0156


def _toe_box() -> Geom:
    return Geom("box", (0.025, 0.0483, _TOE_HZ), pos=(0.02, 0.0, 0.0))


def _hand_geom(side: str) -> Geom:
    sgn = 1.0 if side == "L" else -1.0
    return Geom("capsule", (0.032,), fromto=(0.0, sgn * 0.01, 0.0, 0.0, sgn * 0.075, 0.0))


_D = 1.0  # degrees helper for readability


def _sym(x, y, z):
    return ((-x, x), (-y, y), (-z, z))


def _build_table() -> tuple[BodySpec, ...]:
    leg = dict(kp=800.0, kd=80.0, torque=1000.0)
    rows = [
        BodySpec("Pelvis", None, (0.0, 0.0, 0.0), 16.2,
                 Geom("box", (0.083, 0.1069, 0.0722), pos=(-0.01, 0.0, -0.02))),
    ]
    for s in ("L", "R"):
        rows += [
            BodySpec(f"{s}_Hip", "Pelvis", tuple(_off(f"{s}_Hip")), 7.4, _capsule(f"{s}_Hip", 0.0615, 0.08),
                     _sym(90, 90, 90), **leg),
            BodySpec(f"{s}_Knee", f"{s}_Hip", tuple(_off(f"{s}_Knee")), 3.55, _capsule(f"{s}_Knee", 0.0541, 0.06),
                     ((-5.6, 5.6), (-180, 180), (-5.6, 5.6)), **leg),
            BodySpec(f"{s}_Ankle", f"{s}_Knee", tuple(_off(f"{s}_Ankle")), 1.2, _foot_box(s),
                     _sym(90, 90, 90), **leg),
            BodySpec(f"{s}_Toe", f"{s}_Ankle", tuple(_off(f"{s}_Toe")), 0.3, _toe_box(),
                     ((-45, 45), (-90, 90), (-45, 45)), kp=500.0, kd=50.0, torque=500.0),
        ]
    spine = dict(kp=1000.0, kd=100.0, torque=500.0)
    rows += [
        BodySpec("Torso", "Pelvis", tuple(_off("Torso")), 3.0, _capsule("Torso", 0.085, 0.1), _sym(60, 60, 60), **spine),
        BodySpec("Spine", "Torso", tuple(_off("Spine")), 3.0, _capsule("Spine", 0.09, 0.1), _sym(60, 60, 60), **spine),
        BodySpec("Chest", "Spine", tuple(_off("Chest")), 9.6,
                 Geom("capsule", (0.1002,), fromto=(-0.02, -0.06, 0.09, -0.02, 0.06, 0.09)), _sym(60, 60, 60), **spine),
        BodySpec("Neck", "Chest", tuple(_off("Neck")), 1.0, _capsule("Neck", 0.05, 0.15), _sym(180, 180, 180),
                 kp=500.0, kd=50.0, torque=250.0),
        BodySpec("Head", "Neck", tuple(_off("Head")), 4.3, Geom("sphere", (0.095,), pos=(0.01, 0.0, 0.06)),
                 _sym(90, 90, 90), kp=500.0, kd=50.0, torque=250.0),
    ]
    arm = dict(kp=500.0, kd=50.0, torque=1000.0)
    for s in ("L", "R"):
        rows += [
            BodySpec(f"{s}_Thorax", "Chest", tuple(_off(f"{s}_Thorax")), 1.0, _capsule(f"{s}_Thorax", 0.05, 0.2),
                     _sym(180, 180, 180), **arm),
            BodySpec(f"{s}_Shoulder", f"{s}_Thorax", tuple(_off(f"{s}_Shoulder")), 2.0,
                     _capsule(f"{s}_Shoulder", 0.0517, 0.1), _sym(180, 180, 180), **arm),
            BodySpec(f"{s}_Elbow", f"{s}_Shoulder", tuple(_off(f"{s}_Elbow")), 1.2,
                     _capsule(f"{s}_Elbow", 0.0405, 0.08), _sym(180, 180, 180), kp=500.0, kd=50.0, torque=250.0),
            BodySpec(f"{s}_Wrist", f"{s}_Elbow", tuple(_off(f"{s}_Wrist")), 0.5, _capsule(f"{s}_Wrist", 0.035, 0.05),
                     _sym(180, 180, 180), kp=300.0, kd=30.0, torque=250.0),
            BodySpec(f"{s}_Hand", f"{s}_Wrist", tuple(_off(f"{s}_Hand")), 0.3, _hand_geom(s),
                     _sym(180, 180, 180), kp=300.0, kd=30.0, torque=250.0),
        ]
    by_name = {b.name: b for b in rows}
    return tuple(by_name[n] for n in BODY_NAMES)


BODIES: tuple[BodySpec, ...] = _build_table()
NUM_BODIES = len(BODIES)  # 24
BODY_INDEX = {n: i for i, n in enumerate(BODY_NAMES)}
PARENT_INDEX = np.array([-1 if b.parent is None else BODY_INDEX[b.parent] for b in BODIES], dtype=np.int64)
OFFSETS = np.array([b.offset for b in BODIES], dtype=np.float64)  # (24, 3) parent->joint, Z-up
JOINT_BODIES: tuple[str, ...] = BODY_NAMES[1:]  # 23 actuated joints
AXES = ("x", "y", "z")
HINGE_NAMES: tuple[str, ...] = tuple(f"{b}_{a}" for b in JOINT_BODIES for a in AXES)  # 69
NUM_JOINTS = len(JOINT_BODIES)  # 23
NUM_HINGES = len(HINGE_NAMES)  # 69
ARMATURE = 0.01
TOTAL_MASS = float(sum(b.mass for b in BODIES))

HINGE_LIMITS = np.deg2rad(np.array([b.limits_deg for b in BODIES[1:]], dtype=np.float64)).reshape(NUM_HINGES, 2)
HINGE_KP = np.repeat([b.kp for b in BODIES[1:]], 3).astype(np.float64)
HINGE_KD = np.repeat([b.kd for b in BODIES[1:]], 3).astype(np.float64)
HINGE_TORQUE = np.repeat([b.torque for b in BODIES[1:]], 3).astype(np.float64)
# action a in [-1, 1] -> PD target = ACTION_OFFSET + ACTION_SCALE * a (DESIGN.md)
ACTION_OFFSET = HINGE_LIMITS.mean(axis=1)
ACTION_SCALE = np.minimum(1.2 * np.abs(HINGE_LIMITS).max(axis=1), np.pi)


# --- BlazePose-convention keypoint sites ---------------------------------------------------

@dataclass(frozen=True)
class SiteSpec:
    name: str          # BlazePose landmark name
    blazepose: int     # BlazePose landmark index (0..32)
    body: str
    offset: tuple      # in the body frame, metres, Z-up


def _site_table() -> tuple[SiteSpec, ...]:
    rows = [SiteSpec("nose", 0, "Head", (0.105, 0.0, 0.055))]
    for s, sgn, lo in (("L", 1.0, "left"), ("R", -1.0, "right")):
        i = 0 if s == "L" else 1  # BlazePose: left landmarks are odd, right even (from 11 on)
        toe = _off(f"{s}_Toe")
        rows += [
            SiteSpec(f"{lo}_ear", 7 + i, "Head", (0.0, sgn * 0.075, 0.06)),
            SiteSpec(f"{lo}_shoulder", 11 + i, f"{s}_Shoulder", (0.0, 0.0, 0.025)),
            SiteSpec(f"{lo}_elbow", 13 + i, f"{s}_Elbow", (0.0, 0.0, 0.0)),
            SiteSpec(f"{lo}_wrist", 15 + i, f"{s}_Wrist", (0.0, 0.0, 0.0)),
            SiteSpec(f"{lo}_hip", 23 + i, f"{s}_Hip", (0.0, sgn * 0.025, 0.035)),
            SiteSpec(f"{lo}_knee", 25 + i, f"{s}_Knee", (0.03, 0.0, 0.0)),
            SiteSpec(f"{lo}_ankle", 27 + i, f"{s}_Ankle", (0.0, 0.0, 0.0)),
            SiteSpec(f"{lo}_heel", 29 + i, f"{s}_Ankle", (-0.065, 0.0, round(toe[2] - _TOE_HZ + 0.012, 4))),
            SiteSpec(f"{lo}_foot_index", 31 + i, f"{s}_Toe", (0.045, 0.0, -0.004)),
        ]
    return tuple(sorted(rows, key=lambda r: r.blazepose))


SITES: tuple[SiteSpec, ...] = _site_table()
SITE_NAMES: tuple[str, ...] = tuple(s.name for s in SITES)
SITE_INDEX = {n: i for i, n in enumerate(SITE_NAMES)}
SITE_BLAZEPOSE = np.array([s.blazepose for s in SITES], dtype=np.int64)
# The 12 sites the student's ray displacements use (PhysHMR): shoulders, elbows, wrists,
# hips, knees, ankles — in this order.
RAY_SITE_NAMES: tuple[str, ...] = (
    "left_shoulder", "right_shoulder", "left_elbow", "right_elbow", "left_wrist", "right_wrist",
    "left_hip", "right_hip", "left_knee", "right_knee", "left_ankle", "right_ankle",
)
RAY_SITE_INDEX = np.array([SITE_INDEX[n] for n in RAY_SITE_NAMES], dtype=np.int64)
RAY_SITE_BLAZEPOSE = SITE_BLAZEPOSE[RAY_SITE_INDEX]

# bodies whose positions matter for contact / AMP
FOOT_BODIES = ("L_Ankle", "L_Toe", "R_Ankle", "R_Toe")
HAND_BODIES = ("L_Hand", "R_Hand")
AMP_KEY_BODIES = ("L_Hand", "R_Hand", "L_Ankle", "R_Ankle")


def standing_height() -> float:
    """Pelvis height that puts the zero-pose soles on the floor (z = 0)."""
    z = {"Pelvis": 0.0}
    for b in BODIES[1:]:
        z[b.name] = z[b.parent] + b.offset[2]
    foot = BODIES[BODY_INDEX["L_Ankle"]].geom
    sole_l = z["L_Ankle"] + foot.pos[2] - foot.size[2]
    foot_r = BODIES[BODY_INDEX["R_Ankle"]].geom
    sole_r = z["R_Ankle"] + foot_r.pos[2] - foot_r.size[2]
    return float(-min(sole_l, sole_r))
