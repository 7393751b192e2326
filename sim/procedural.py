"""Procedural motions of the humanoid, built analytically from hinge trajectories.

``stand``, ``walk`` (straight or along an arc), ``turn`` (walking on a tight arc), ``wave`` and
``random_motion`` return :class:`~physhmr.sim.motion.MotionClip` objects.  They need no data
files, so tests, the demo and the welded-walk test can use them anywhere.

Walking is built from footsteps, not from joint sine waves, so it is physically plausible as a
reference: each foot is flat and fixed on the floor for its whole stance (zero sliding, soles at
z = 0), swings on a smooth arc (minimum-jerk in the plane, a sine in height), and the pelvis moves
along the path with a small vertical bob.  Leg hinges come from an IK solve (hip and knee place
the ankle; the ankle hinge then makes the foot flat with the path heading), arms swing against
the legs.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import rotations as rot
from . import skeleton as sk
from .motion import MotionClip
from .retarget import RefineOptions, fk_numpy, refine_positions

J = {n: i for i, n in enumerate(sk.JOINT_BODIES)}  # joint index (hinges J*3 .. J*3+2)


def _h(name: str, axis: str) -> int:
    return J[name] * 3 + "xyz".index(axis)


# arms hanging at the sides, slightly bent elbows (rad)
ARM_DOWN = {("L_Shoulder", "x"): -1.30, ("R_Shoulder", "x"): 1.30,
            ("L_Elbow", "z"): -0.25, ("R_Elbow", "z"): 0.25}


def _rest_hinges(T: int) -> np.ndarray:
    h = np.zeros((T, sk.NUM_HINGES))
    for (b, a), v in ARM_DOWN.items():
        h[:, _h(b, a)] = v
    return h


def _ident_quat(T: int) -> np.ndarray:
    q = np.zeros((T, 4))
    q[:, 0] = 1.0
    return q


def stand(duration: float = 3.0, fps: float = 30.0, *, sway: float = 0.0) -> MotionClip:
    """Standing still, arms at the sides; ``sway`` (rad) rocks the straight body about the ankles
    (forward-backward, 0.25 Hz) with the feet flat on the floor."""
    T = max(1, int(round(duration * fps)) + 1)
    t = np.arange(T) / fps
    h = _rest_hinges(T)
    root = np.zeros((T, 3))
    root[:, 2] = sk.standing_height()
    if sway:
        # inverted-pendulum sway: the straight body rotates about the ankle axis, feet stay flat
        s = sway * np.sin(2 * np.pi * 0.25 * t)
        for side in ("L", "R"):
            h[:, _h(f"{side}_Ankle", "y")] = -s
        # the pelvis turns by s about the axis through the two ankle joints (y)
        ank = fk_numpy(np.array([[0, 0, sk.standing_height()]]), np.eye(3)[None], np.zeros((1, sk.NUM_HINGES)))[0][0]
        ankle_mid = 0.5 * (ank[sk.BODY_INDEX["L_Ankle"]] + ank[sk.BODY_INDEX["R_Ankle"]])
        quat = rot.quat_from_axis("y", s)
        root = ankle_mid + rot.quat_rotate(quat, np.array([0, 0, sk.standing_height()]) - ankle_mid)
        return MotionClip.from_hinges("stand", fps, root, quat, h, {"content": "stand", "source": "procedural"})
    return MotionClip.from_hinges("stand", fps, root, _ident_quat(T), h, {"content": "stand", "source": "procedural"})


@dataclass(frozen=True)
class GaitParams:
    speed: float = 1.2            # m/s along the path
    turn_rate: float = 0.0        # rad/s (positive: turning left)
    cadence: float = 2.0          # steps per second (both feet)
    duty: float = 0.56            # stance fraction of a foot cycle
    step_width: float = 0.09      # lateral distance of each foot from the path, m
    clearance: float = 0.06       # swing foot lift at mid-swing, m (sin^2 profile)
    pelvis_drop: float = 0.09     # pelvis below standing height, m (so the knees never lock)
    bob: float = 0.012            # vertical pelvis oscillation amplitude, m
    arm_swing: float = 0.35       # shoulder swing amplitude, rad


def _min_jerk(s: np.ndarray) -> np.ndarray:
    s = np.clip(s, 0.0, 1.0)
    return s ** 3 * (10 - 15 * s + 6 * s ** 2)


def walk(duration: float = 4.0, fps: float = 30.0, *, speed: float = 1.2, turn_rate: float = 0.0,
         name: str = "walk", params: GaitParams | None = None) -> MotionClip:
    """Walking along a path that starts at the origin heading +x (see the module docstring)."""
    p = params or GaitParams(speed=speed, turn_rate=turn_rate)
    T = int(round(duration * fps)) + 1
    t = np.arange(T) / fps
    period = 2.0 / p.cadence                    # one full cycle = two steps
    # path (pelvis ground projection) and heading
    psi = p.turn_rate * t

    def path_xy(tt: np.ndarray) -> np.ndarray:
        tt = np.asarray(tt, dtype=np.float64)
        if abs(p.turn_rate) < 1e-9:
            return np.stack([p.speed * tt, np.zeros_like(tt)], axis=-1)
        r = p.speed / p.turn_rate
        a = p.turn_rate * tt
        return np.stack([r * np.sin(a), r * (1 - np.cos(a))], axis=-1)

    # standing geometry: ankle joint height above the sole plane, hip height
    zero = fk_numpy(np.array([[0.0, 0.0, sk.standing_height()]]), np.eye(3)[None], np.zeros((1, sk.NUM_HINGES)))[0][0]
    ankle_h = {s: zero[sk.BODY_INDEX[f"{s}_Ankle"], 2] for s in "LR"}

    ankle_target = {}
    foot_heading = {}
    for side, phase0 in (("L", 0.0), ("R", 0.5)):
        # this foot's cycle phase: stance on [0, duty), swing on [duty, 1); cycle k's stance is
        # centred at time (k + duty/2 - phase0) * period
        ph = (t / period + phase0) % 1.0
        cyc = np.floor(t / period + phase0)
        sgn = 1.0 if side == "L" else -1.0

        def footstep(k: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            tm = (k + p.duty / 2 - phase0) * period
            hd = p.turn_rate * tm
            lat = np.stack([-np.sin(hd), np.cos(hd)], axis=-1)
            # mid-stance: the ankle right below the hip, so the reach is symmetric
            return path_xy(tm) + lat * (sgn * p.step_width), hd

        in_stance = ph < p.duty
        prev_xy, prev_hd = footstep(cyc)        # the stance of this cycle (current or just left)
        next_xy, next_hd = footstep(cyc + 1)
        s = np.where(in_stance, 0.0, (ph - p.duty) / (1.0 - p.duty))
        m = _min_jerk(s)
        xy = prev_xy * (1 - m)[:, None] + next_xy * m[:, None]
        z = ankle_h[side] + np.where(in_stance, 0.0, p.clearance * np.sin(np.pi * s) ** 2)
        ankle_target[side] = np.concatenate([xy, z[:, None]], axis=1)
        foot_heading[side] = prev_hd * (1 - m) + next_hd * m

    # pelvis: on the path, lowered, bobbing twice a cycle (highest at mid-stance)
    root = np.zeros((T, 3))
    root[:, :2] = path_xy(t)
    ph_l = (t / period) % 1.0
    root[:, 2] = sk.standing_height() - p.pelvis_drop + p.bob * np.cos(4 * np.pi * (ph_l - p.duty / 2))
    root_q = rot.quat_from_axis("z", psi)
    root_R = rot.quat_to_mat(root_q)

    # initial guess: arms down, knees slightly bent
    h0 = _rest_hinges(T)
    # sagittal two-link IK for the initial guess (puts the knee on its forward-bent branch)
    l1 = np.linalg.norm(sk.OFFSETS[sk.BODY_INDEX["L_Knee"]])
    l2 = np.linalg.norm(sk.OFFSETS[sk.BODY_INDEX["L_Ankle"]])
    for side in "LR":
        hip = root + np.einsum("tij,j->ti", root_R, sk.OFFSETS[sk.BODY_INDEX[f"{side}_Hip"]])
        d_w = ankle_target[side] - hip
        d = np.einsum("tji,tj->ti", root_R, d_w)               # in the pelvis frame
        dist = np.clip(np.linalg.norm(d[:, [0, 2]], axis=1), 0.3, 0.995 * (l1 + l2))
        knee = np.pi - np.arccos(np.clip((l1 ** 2 + l2 ** 2 - dist ** 2) / (2 * l1 * l2), -1, 1))
        phi = np.arctan2(d[:, 0], -d[:, 2])
        beta = np.arcsin(np.clip(l2 * np.sin(knee) / dist, -1, 1))
        h0[:, _h(f"{side}_Knee", "y")] = knee
        h0[:, _h(f"{side}_Hip", "y")] = -(phi + beta)
    # arm swing against the legs (left arm forward when the right leg is forward)
    swing = p.arm_swing * np.sin(2 * np.pi * ph_l)
    h0[:, _h("L_Shoulder", "z")] += swing
    h0[:, _h("R_Shoulder", "z")] += swing
    # IK: pelvis pinned, ankles on their targets
    kidx = np.array([sk.BODY_INDEX[n] for n in ("Pelvis", "L_Ankle", "R_Ankle")])
    target = np.stack([root, ankle_target["L"], ankle_target["R"]], axis=1)
    opt = RefineOptions(iterations=25, prior=1e-5, root_prior=1e3, limit_weight=1.0, damping=1e-5)
    root_pos, root_R2, h = refine_positions(root, root_R, h0, kidx, target, np.array([100.0, 100.0, 100.0]), opt)
    # keep the arms and trunk exactly as designed (the IK only needed the legs)
    legs = np.zeros(sk.NUM_HINGES, dtype=bool)
    for side in "LR":
        for b in ("Hip", "Knee"):
            legs[J[f"{side}_{b}"] * 3: J[f"{side}_{b}"] * 3 + 3] = True
    h = np.where(legs[None], h, h0)
    # ankles: the foot body's world rotation is the foot heading (flat foot)
    _, R, _ = fk_numpy(root_pos, root_R2, h)
    for side in "LR":
        Rk = R[:, sk.BODY_INDEX[f"{side}_Knee"]]
        Rf = rot.quat_to_mat(rot.quat_from_axis("z", foot_heading[side]))
        local = np.swapaxes(Rk, -1, -2) @ Rf
        a = rot.mat_to_xyz(local)
        h[:, J[f"{side}_Ankle"] * 3: J[f"{side}_Ankle"] * 3 + 3] = rot.unwrap_xyz(a)
    meta = {"content": name, "source": "procedural", "speed": f"{p.speed}", "turn_rate": f"{p.turn_rate}"}
    return MotionClip.from_hinges(name, fps, root_pos, rot.mat_to_quat(root_R2), h, meta)


def turn(duration: float = 4.0, fps: float = 30.0, *, turn_rate: float = 0.8, speed: float = 0.5) -> MotionClip:
    """Walking on a tight arc (heading changes by ``turn_rate`` rad/s; left for positive)."""
    return walk(duration, fps, speed=speed, turn_rate=turn_rate, name="turn",
                params=GaitParams(speed=speed, turn_rate=turn_rate, cadence=1.7, step_width=0.1))


def wave(duration: float = 4.0, fps: float = 30.0, *, side: str = "R", frequency: float = 1.5) -> MotionClip:
    """Standing, raising one arm (0.6 s), waving the forearm side to side, lowering it at the end."""
    if side not in ("L", "R"):
        raise ValueError(f"wave side must be 'L' or 'R', got {side!r}")
    clip = stand(duration, fps)
    T = clip.num_frames
    t = np.arange(T) / fps
    h = clip.hinges.copy()
    sgn = 1.0 if side == "R" else -1.0
    ramp = _min_jerk(np.minimum(t / 0.6, (duration - t) / 0.6))
    sh, el = _h(f"{side}_Shoulder", "x"), _h(f"{side}_Elbow", "x")
    elz = _h(f"{side}_Elbow", "z")
    # shoulder from hanging (+-1.30) to just above horizontal (-+0.2); forearm up, oscillating
    h[:, sh] = sgn * (1.30 * (1 - ramp) - 0.2 * ramp)
    h[:, elz] = h[:, elz] * (1 - ramp)
    osc = 0.35 * np.sin(2 * np.pi * frequency * np.clip(t - 0.6, 0, None))
    h[:, el] = sgn * ramp * (-1.45 + osc)
    return MotionClip.from_hinges(f"wave_{side.lower()}", fps, clip.root_pos, clip.root_quat, h,
                                  {"content": "wave", "source": "procedural", "side": side})


def random_motion(seed: int = 0, duration: float = 2.0, fps: float = 30.0, *, amplitude: float = 0.8,
                  name: str | None = None) -> MotionClip:
    """A smooth random motion: every hinge a sum of 3 random sinusoids (|angle| <= amplitude,
    inside the limits), the root wandering and turning.  For tests, not a plausible human motion."""
    rng = np.random.default_rng(seed)
    T = int(round(duration * fps)) + 1
    t = np.arange(T) / fps
    freq = rng.uniform(0.2, 1.2, size=(3, sk.NUM_HINGES))
    phase = rng.uniform(0, 2 * np.pi, size=(3, sk.NUM_HINGES))
    amp = rng.uniform(0.2, 1.0, size=(3, sk.NUM_HINGES))
    amp = amp / amp.sum(0) * amplitude
    h = (amp[:, None] * np.sin(2 * np.pi * freq[:, None] * t[None, :, None] + phase[:, None])).sum(0)
    lo, hi = sk.HINGE_LIMITS[:, 0], sk.HINGE_LIMITS[:, 1]
    h = np.clip(h, 0.9 * lo, 0.9 * hi)
    root = np.stack([0.3 * np.sin(0.7 * t + rng.uniform(0, 6)), 0.3 * np.sin(0.5 * t + rng.uniform(0, 6)),
                     1.0 + 0.05 * np.sin(1.3 * t)], axis=1)
    aa = np.stack([0.3 * np.sin(0.9 * t), 0.2 * np.sin(0.6 * t + 1), 1.5 * np.sin(0.4 * t)], axis=1)
    q = rot.axis_angle_to_quat(aa)
    return MotionClip.from_hinges(name or f"random_{seed}", fps, root, q, h, {"source": "procedural", "seed": str(seed)})
