"""BVH -> humanoid retargeting through a joint-map TOML, and the numbers that judge it.

Pipeline (:func:`retarget`):

1. Source FK (``BvhMotion.fk``): world joint positions and rotations, metres, our Z-up frame.
2. Rest alignment from bone directions.  For every mapped source joint ``s`` a constant rotation
   ``G_rest(s)`` takes the source joint's local frame to the pose its targets have in our T-pose:
   it sends the source bone (``s`` -> its child, in ``s``'s frame) onto the target bone in our
   T-pose, and the map's ``twist`` axis pair (a source-local axis, the target axis it lies along)
   fixes the roll about the bone.  Bones of zero length (Bandai's End Sites) inherit their
   parent's alignment.  Then the source joint, seen in our body frames, has the world rotation
   ``Rg(s) = G_s @ G_rest(s)^T`` and the T-pose of the source coincides with ours.
3. Rotation transfer.  A source joint's aligned local rotation ``L = Rg(parent)^T Rg(s)`` is
   spread over its target bodies (``weights``: fractional powers of L along the chain); target
   bodies no source joint maps to (Bandai has no hands) are held at zero.  Local rotations are
   decomposed into the 69 hinge angles on one continuous branch.
4. Position refinement: the source is scaled uniformly to the humanoid (the map's ``scale``: a
   number, or ``"legs"`` for the ratio of hip-knee-ankle lengths), and a Levenberg-Marquardt solve
   over (root position, root rotation, 69 hinges), vectorised over frames, moves the mapped joints
   onto the scaled source joint positions with the map's per-joint weights; a prior keeps the
   hinges near the rotation transfer (much stiffer on the spine beyond an optional free band
   ``trunk_free``, so proportions are not made up by folding it), a penalty
   keeps them inside the skeleton's limits, and a temporal smoothness term carries the arms
   through gimbal lock without jumps (see :func:`refine_positions`).
5. Height offset: the clip is shifted vertically so the feet's soles (the foot and toe boxes of
   the skeleton table) touch the floor; no sole goes below -1 cm on any frame.

:class:`RetargetResult` (joint errors before/after refinement) and :func:`foot_metrics` give the
figures ``bench/retarget.py`` reports.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

import numpy as np

from . import rotations as rot
from . import skeleton as sk
from .bvh import BvhError, BvhMotion, up_axis_matrix, units_scale
from .motion import MotionClip, local_quat_to_hinges

_AXES = {"+x": (1.0, 0, 0), "-x": (-1.0, 0, 0), "+y": (0, 1.0, 0), "-y": (0, -1.0, 0),
         "+z": (0, 0, 1.0), "-z": (0, 0, -1.0)}
MAX_PENETRATION = 0.01  # m: no sole deeper than this below the floor after the height offset


class RetargetError(ValueError):
    """A joint map that does not fit the skeletons, or a source motion the map cannot use."""


# --- joint map -----------------------------------------------------------------------------

@dataclass(frozen=True)
class RotationMap:
    source: str                        # source (BVH) joint
    targets: tuple[str, ...]           # target bodies, parent first, along one chain
    weights: tuple[float, ...]         # share of the source rotation each target takes (sum 1)
    child: str | None                  # source child defining the bone (None: the only child)
    twist: tuple[str, str] | None      # (source-local axis, target T-pose axis), e.g. ("+z", "+y")
    direction: tuple[float, float, float] | None = None  # the bone's direction in our T-pose
    # (Z-up; default: our own bone between the mapped bodies)


@dataclass(frozen=True)
class JointMap:
    name: str
    units: str
    up: str
    scale: str | float                 # "legs" or a number (metres per source metre)
    rotations: tuple[RotationMap, ...]
    positions: dict[str, str]          # target body -> source joint whose position it should match
    position_weights: dict[str, float] = field(default_factory=dict)
    root: str = "Pelvis"
    # target body -> (source joint, source joint whose frame carries the offset, offset (m) in the
    # body frame our transfer gives that joint): the point the refinement fits instead of the
    # [positions] joint (errors stay against the latter)
    fit_points: dict[str, tuple[str, str, tuple[float, float, float]]] = field(default_factory=dict)
    source_path: str = "<memory>"

    @classmethod
    def from_toml(cls, path: str | Path) -> "JointMap":
        path = Path(path)
        try:
            data = tomllib.loads(path.read_text())
        except OSError as exc:
            raise RetargetError(f"{path}: cannot read joint map: {exc}") from None
        except tomllib.TOMLDecodeError as exc:
            raise RetargetError(f"{path}: invalid TOML: {exc}") from None
        return cls.from_dict(data, str(path))

    @classmethod
    def from_dict(cls, data: dict, source_path: str = "<memory>") -> "JointMap":
        src = data.get("source", {})
        units = src.get("units", "cm")
        up = src.get("up", "y")
        try:
            units_scale(units, source_path)
            up_axis_matrix(up, source_path)
        except BvhError as exc:
            raise RetargetError(f"{source_path}: [source] {exc}") from None
        scale = src.get("scale", "legs")
        if not (scale == "legs" or (isinstance(scale, (int, float)) and scale > 0)):
            raise RetargetError(f"{source_path}: [source] scale must be \"legs\" or a positive number, got {scale!r}")
        rots = []
        seen_targets: dict[str, str] = {}
        for sname, r in data.get("rotations", {}).items():
            targets = tuple(r.get("targets", ()))
            if not targets:
                raise RetargetError(f"{source_path}: [rotations.{sname}] needs a non-empty 'targets' list")
            for t in targets:
                if t not in sk.BODY_INDEX:
                    raise RetargetError(f"{source_path}: [rotations.{sname}] unknown target body {t!r} "
                                        f"(bodies: {', '.join(sk.BODY_NAMES)})")
                if t in seen_targets:
                    raise RetargetError(f"{source_path}: target body {t!r} mapped from both {seen_targets[t]!r} and {sname!r}")
                seen_targets[t] = sname
            for a, b in zip(targets[:-1], targets[1:]):
                if sk.PARENT_INDEX[sk.BODY_INDEX[b]] != sk.BODY_INDEX[a]:
                    raise RetargetError(f"{source_path}: [rotations.{sname}] targets must form a chain; "
                                        f"{b!r} is not a child of {a!r}")
            weights = tuple(float(w) for w in r.get("weights", [1.0 / len(targets)] * len(targets)))
            if len(weights) != len(targets) or abs(sum(weights) - 1.0) > 1e-6 or min(weights) < 0:
                raise RetargetError(f"{source_path}: [rotations.{sname}] weights {list(weights)} must be "
                                    f"{len(targets)} non-negative numbers summing to 1")
            twist = r.get("twist")
            if twist is not None:
                if len(twist) != 2 or any(a not in _AXES for a in twist):
                    raise RetargetError(f"{source_path}: [rotations.{sname}] twist must be two of "
                                        f"{', '.join(_AXES)}, got {twist!r}")
                twist = (twist[0], twist[1])
            direction = r.get("direction")
            if direction is not None:
                if isinstance(direction, str):
                    if direction not in _AXES:
                        raise RetargetError(f"{source_path}: [rotations.{sname}] direction {direction!r} is not one of "
                                            f"{', '.join(_AXES)} or a 3-vector")
                    direction = _AXES[direction]
                if len(direction) != 3 or not np.all(np.isfinite(direction)) or np.linalg.norm(direction) < 1e-6:
                    raise RetargetError(f"{source_path}: [rotations.{sname}] direction must be a non-zero 3-vector, "
                                        f"got {direction!r}")
                direction = tuple(float(x) for x in direction)
            rots.append(RotationMap(sname, targets, weights, r.get("child"), twist, direction))
        by_source_names = {r.source for r in rots}
        root = data.get("root", "Pelvis")
        if root not in seen_targets:
            raise RetargetError(f"{source_path}: the root body {root!r} has no source rotation")
        positions = dict(data.get("positions", {}))
        for t in positions:
            if t not in sk.BODY_INDEX:
                raise RetargetError(f"{source_path}: [positions] unknown target body {t!r}")
        if root not in positions:
            raise RetargetError(f"{source_path}: [positions] must map the root body {root!r}")
        pw = {k: float(v) for k, v in data.get("position_weights", {}).items()}
        for t in pw:
            if t not in positions:
                raise RetargetError(f"{source_path}: [position_weights] {t!r} is not in [positions]")
        fit_points = {}
        for t, spec in data.get("fit_points", {}).items():
            where = f"{source_path}: [fit_points.{t}]"
            if t not in positions:
                raise RetargetError(f"{where}: {t!r} is not in [positions] (its error is reported against that joint)")
            if not isinstance(spec, dict) or "joint" not in spec:
                raise RetargetError(f"{where}: needs joint = \"<source joint>\", optionally frame = \"<source joint>\" "
                                    f"and offset = \"<body>\", \"-<body>\" or [x, y, z] (m)")
            j = spec["joint"]
            fr = spec.get("frame", j)
            if fr not in by_source_names:
                raise RetargetError(f"{where}: frame joint {fr!r} has no [rotations.{fr}] (its aligned frame carries the offset)")
            off = spec.get("offset", [0.0, 0.0, 0.0])
            if isinstance(off, str):
                body = off.lstrip("-")
                if body not in sk.BODY_INDEX:
                    raise RetargetError(f"{where}: offset {off!r} names no body of our skeleton "
                                        f"(\"<body>\" / \"-<body>\": that body's offset from its parent)")
                vec = tuple(float(x) * (-1.0 if off.startswith("-") else 1.0) for x in sk.OFFSETS[sk.BODY_INDEX[body]])
            else:
                try:
                    vec = tuple(float(x) for x in off)
                except (TypeError, ValueError):
                    vec = ()
                if len(vec) != 3 or not np.all(np.isfinite(vec)):
                    raise RetargetError(f"{where}: offset must be \"<body>\" / \"-<body>\" (that body's offset "
                                        f"from its parent in our skeleton table) or a finite 3-vector in metres, got {off!r}")
            fit_points[t] = (j, fr, vec)
        return cls(data.get("name", Path(source_path).stem), units, up, scale, tuple(rots), positions, pw,
                   root, fit_points, source_path)

    def check_source(self, motion: BvhMotion) -> None:
        """Raise naming the map, the file and the joint when the map names a joint the BVH lacks."""
        names = set(motion.names)
        for r in self.rotations:
            for j in (r.source, r.child):
                if j is not None and j not in names:
                    raise RetargetError(f"{self.source_path}: joint {j!r} (rotations.{r.source}) is not in "
                                        f"{motion.source} (joints: {', '.join(motion.names)})")
        for t, j in self.positions.items():
            if j not in names:
                raise RetargetError(f"{self.source_path}: joint {j!r} (positions.{t}) is not in {motion.source}")
        for t, (j, fr, _) in self.fit_points.items():
            for name in (j, fr):
                if name not in names:
                    raise RetargetError(f"{self.source_path}: joint {name!r} (fit_points.{t}) is not in {motion.source}")

    @classmethod
    def identity(cls, up: str = "y", units: str = "cm") -> "JointMap":
        """The map of a BVH written from our own skeleton by :func:`clip_to_bvh` (every body to itself)."""
        M = up_axis_matrix(up)
        rots = []
        for b in sk.BODY_NAMES:
            # any axis not along the bone gives the identity alignment; pick ours' x or y
            kids = [c for c in range(sk.NUM_BODIES) if sk.PARENT_INDEX[c] == sk.BODY_INDEX[b]]
            bone = sk.OFFSETS[kids[0]] if kids else np.array([0.0, 0.0, 1.0])
            ours = "+x" if abs(bone[0]) < 0.7 * np.linalg.norm(bone) else "+y"
            file_axis = M.T @ np.array(_AXES[ours])
            name = next(k for k, v in _AXES.items() if np.allclose(v, file_axis))
            rots.append({"source": b, "targets": [b], "child": sk.BODY_NAMES[kids[0]] if kids else None,
                         "twist": [name, ours]})
        data = {"name": "humanoid-identity", "source": {"units": units, "up": up, "scale": 1.0},
                "rotations": {r["source"]: {k: v for k, v in r.items() if k != "source" and v is not None} for r in rots},
                "positions": {b: b for b in sk.BODY_NAMES}}
        return cls.from_dict(data, "<identity map>")


def default_map_path() -> Path:
    return Path(str(resources.files("physhmr.sim").joinpath("maps/bandai.toml")))


def load_map(path: str | Path | None = None) -> JointMap:
    """A joint map: a TOML path, None for the shipped Bandai-Namco map, or "identity" for BVH
    files of our own skeleton as ``clip_to_bvh`` / ``physhmr motion export-bvh`` write them
    (Y-up, centimetres)."""
    if path is not None and str(path) == "identity":
        return JointMap.identity(up="y", units="cm")
    return JointMap.from_toml(path if path is not None else default_map_path())


# --- humanoid rest geometry ------------------------------------------------------------------

def tpose_positions() -> np.ndarray:
    """(24, 3) joint positions of our T-pose (zero hinges), pelvis at the origin."""
    p = np.zeros((sk.NUM_BODIES, 3))
    for i in range(1, sk.NUM_BODIES):
        p[i] = p[sk.PARENT_INDEX[i]] + sk.OFFSETS[i]
    return p


_DESC = np.zeros((sk.NUM_BODIES, sk.NUM_BODIES), dtype=bool)  # _DESC[j, k]: k is j or below j
for _k in range(sk.NUM_BODIES):
    _j = _k
    while _j >= 0:
        _DESC[_j, _k] = True
        _j = sk.PARENT_INDEX[_j]


def fk_numpy(root_pos: np.ndarray, root_rot: np.ndarray, hinges: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Vectorised FK of the skeleton table (no MuJoCo): (T,3), (T,3,3), (T,69) ->
    body positions (T,24,3), body rotations (T,24,3,3), hinge axes in world (T,23,3,3) [joint, axis x/y/z]."""
    T = hinges.shape[0]
    h = hinges.reshape(T, sk.NUM_JOINTS, 3)
    pos = np.empty((T, sk.NUM_BODIES, 3))
    R = np.empty((T, sk.NUM_BODIES, 3, 3))
    axes = np.empty((T, sk.NUM_JOINTS, 3, 3))
    pos[:, 0] = root_pos
    R[:, 0] = root_rot
    rx = _rot_x(h[..., 0])
    ry = _rot_y(h[..., 1])
    rz = _rot_z(h[..., 2])
    for b in range(1, sk.NUM_BODIES):
        p = sk.PARENT_INDEX[b]
        Rp = R[:, p]
        pos[:, b] = pos[:, p] + Rp @ sk.OFFSETS[b]
        j = b - 1
        Rx = Rp @ rx[:, j]
        Rxy = Rx @ ry[:, j]
        axes[:, j, 0] = Rp[:, :, 0]
        axes[:, j, 1] = Rx[:, :, 1]
        axes[:, j, 2] = Rxy[:, :, 2]
        R[:, b] = Rxy @ rz[:, j]
    return pos, R, axes


def _rot_x(a):
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return np.stack([o, z, z, z, c, -s, z, s, c], -1).reshape(a.shape + (3, 3))


def _rot_y(a):
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return np.stack([c, z, s, z, o, z, -s, z, c], -1).reshape(a.shape + (3, 3))


def _rot_z(a):
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return np.stack([c, -s, z, s, c, z, z, z, o], -1).reshape(a.shape + (3, 3))


def _frame(u: np.ndarray, a: np.ndarray) -> np.ndarray:
    e1 = u / np.linalg.norm(u)
    a = a - (a @ e1) * e1
    n = np.linalg.norm(a)
    if n < 1e-6:
        # twist axis along the bone: any perpendicular will do
        a = np.cross(e1, [1.0, 0, 0]) if abs(e1[0]) < 0.9 else np.cross(e1, [0, 1.0, 0])
        n = np.linalg.norm(a)
    e2 = a / n
    return np.stack([e1, e2, np.cross(e1, e2)], axis=1)


def _min_rotation(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    u = u / np.linalg.norm(u)
    v = v / np.linalg.norm(v)
    c = float(u @ v)
    if c < -0.999999:
        ax = np.cross(u, [1.0, 0, 0]) if abs(u[0]) < 0.9 else np.cross(u, [0, 1.0, 0])
        return rot.quat_to_mat(rot.axis_angle_to_quat(np.pi * ax / np.linalg.norm(ax)))
    w = np.cross(u, v)
    K = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])
    return np.eye(3) + K + K @ K / (1.0 + c)


# --- retargeting ---------------------------------------------------------------------------

@dataclass
class RefineOptions:
    iterations: int = 10
    prior: float = 3e-3          # weight of (hinge - rotation transfer)^2, m^2 per rad^2
    trunk_prior: float = 0.3     # Torso, Spine, Chest, Neck, Head, L/R_Thorax: weight of the deviation beyond ``trunk_free``
    trunk_free: float = 0.0      # rad: a band around the rotation transfer in which the trunk hinges pay ``prior`` only
    root_prior: float = 1e-3     # weight of the root rotation change, m^2 per rad^2
    limit_weight: float = 0.3    # weight of squared limit violations, m^2 per rad^2
    damping: float = 1e-4        # initial Levenberg damping
    smooth: float = 0.1          # arm joints: weight of |q - mean of its neighbours|^2, m^2 per rad^2
    smooth_base: float = 0.003   # the same weight for the other joints
    smooth_radius: int = 8       # neighbours on each side in that mean (triangular weights)


@dataclass
class RetargetResult:
    clip: MotionClip
    scale: float                       # source metres -> humanoid metres
    height_offset: float               # m added to the root height
    error_transfer: np.ndarray         # (T, K) joint position error (m) after rotation transfer
    error_refined: np.ndarray          # (T, K) after the position refinement (equal if not refined)
    error_bodies: tuple[str, ...]      # the K target bodies with a position target
    target_positions: np.ndarray       # (T, K, 3) scaled source positions (after the height offset)
    transfer_hinges: np.ndarray | None = None  # (T, 69) hinges of the rotation transfer (before refinement)
    error_fit: np.ndarray | None = None  # (T, K) after refinement, against the points it fitted
    # (differs from error_refined only for bodies with a [fit_points] entry)


def source_scale(motion: BvhMotion, jmap: JointMap) -> float:
    if jmap.scale != "legs":
        return float(jmap.scale)
    need = ("L_Hip", "L_Knee", "L_Ankle")
    if any(n not in jmap.positions for n in need):
        raise RetargetError(f"{jmap.source_path}: scale = \"legs\" needs positions for {', '.join(need)}")
    tp = tpose_positions()
    tgt = sum(np.linalg.norm(tp[sk.BODY_INDEX[b]] - tp[sk.BODY_INDEX[a]]) for a, b in zip(need[:-1], need[1:]))
    # source leg length from its rest offsets (position channels of the first frame where present)
    gpos, _ = _rest_fk(motion, jmap)
    src_idx = [motion.index(jmap.positions[n]) for n in need]
    srcl = sum(np.linalg.norm(gpos[b] - gpos[a]) for a, b in zip(src_idx[:-1], src_idx[1:]))
    if srcl < 1e-6:
        raise RetargetError(f"{motion.source}: leg length is zero; cannot scale by legs")
    return float(tgt / srcl)


def _rest_fk(motion: BvhMotion, jmap: JointMap) -> tuple[np.ndarray, np.ndarray]:
    """Source joint positions at zero rotation (our axes, metres) and the local bone offsets (J,3)."""
    scale = units_scale(jmap.units, motion.source)
    M = up_axis_matrix(jmap.up, motion.source)
    _, trans = motion.local_transforms()
    loc = (trans[0] * scale) @ M.T  # (J, 3) local offsets in our axes
    p = np.zeros((len(motion.joints), 3))
    for i, j in enumerate(motion.joints):
        p[i] = loc[i] if j.parent < 0 else p[j.parent] + loc[i]
    return p, loc


def rest_alignment(motion: BvhMotion, jmap: JointMap) -> dict[str, np.ndarray]:
    """G_rest(s) (3x3) for every mapped source joint: source-local frame -> our T-pose frame."""
    M = up_axis_matrix(jmap.up, motion.source)
    _, loc = _rest_fk(motion, jmap)
    tp = tpose_positions()
    by_source = {r.source: r for r in jmap.rotations}
    first_target = {r.source: r.targets[0] for r in jmap.rotations}
    out: dict[str, np.ndarray] = {}

    def children(i: int) -> list[int]:
        return [k for k, j in enumerate(motion.joints) if j.parent == i]

    order = [j.name for j in motion.joints]  # parents come before children in a BVH
    for name in order:
        if name not in by_source:
            continue
        r = by_source[name]
        si = motion.index(name)
        kids = children(si)
        if r.child is not None:
            child = motion.index(r.child)
            if motion.joints[child].parent != si:
                raise RetargetError(f"{jmap.source_path}: rotations.{name}.child = {r.child!r} is not a child of {name!r} "
                                    f"in {motion.source}")
        elif len(kids) == 1:
            child = kids[0]
        elif not kids:
            child = None
        else:
            raise RetargetError(f"{jmap.source_path}: rotations.{name}: joint has {len(kids)} children in "
                                f"{motion.source}; name the bone's child with 'child = ...'")
        bone_src = loc[child] if child is not None else np.zeros(3)
        if np.linalg.norm(bone_src) < 1e-6:
            # zero-length bone: inherit the parent's alignment (its local frame at zero rotation)
            pi = motion.joints[si].parent
            while pi >= 0 and motion.joints[pi].name not in out:
                pi = motion.joints[pi].parent
            out[name] = out[motion.joints[pi].name] if pi >= 0 else np.eye(3)
            continue
        cname = motion.joints[child].name
        if r.direction is not None:
            bone_tgt = np.array(r.direction)
        elif cname not in first_target:
            raise RetargetError(f"{jmap.source_path}: rotations.{name}: its bone's child {cname!r} has no rotation "
                                f"mapping, so the target bone is unknown")
        else:
            bone_tgt = tp[sk.BODY_INDEX[first_target[cname]]] - tp[sk.BODY_INDEX[r.targets[0]]]
        if r.twist is None:
            out[name] = _min_rotation(bone_src, bone_tgt)
        else:
            src_axis = M @ np.array(_AXES[r.twist[0]])
            tgt_axis = np.array(_AXES[r.twist[1]])
            out[name] = _frame(bone_tgt, tgt_axis) @ _frame(bone_src, src_axis).T
    return out


def _mat_power(Rm: np.ndarray, w: float) -> np.ndarray:
    if w == 1.0:
        return Rm
    aa = rot.quat_to_axis_angle(rot.mat_to_quat(Rm))
    return rot.quat_to_mat(rot.axis_angle_to_quat(aa * w))


def transfer_rotations(motion: BvhMotion, jmap: JointMap) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Rotation transfer: (root rotation (T,3,3), local rotations (T,23,3,3), source world positions
    (T,J,3) in metres / our axes, unscaled)."""
    jmap.check_source(motion)
    gpos, grot = motion.fk(units=jmap.units, up=jmap.up)
    T = motion.num_frames
    align = rest_alignment(motion, jmap)
    rg_src = {s: grot[:, motion.index(s)] @ G.T for s, G in align.items()}
    by_source = {r.source: r for r in jmap.rotations}

    def mapped_parent(s: str) -> str | None:
        pi = motion.joints[motion.index(s)].parent
        while pi >= 0 and motion.joints[pi].name not in by_source:
            pi = motion.joints[pi].parent
        return motion.joints[pi].name if pi >= 0 else None

    eye = np.broadcast_to(np.eye(3), (T, 3, 3))
    target_global: dict[int, np.ndarray] = {}
    local = np.broadcast_to(np.eye(3), (T, sk.NUM_JOINTS, 3, 3)).copy()
    group_of = {t: r for r in jmap.rotations for t in r.targets}
    for b in range(sk.NUM_BODIES):
        name = sk.BODY_NAMES[b]
        parent_g = eye if b == 0 else target_global[sk.PARENT_INDEX[b]]
        r = group_of.get(name)
        if r is None:
            g = parent_g  # unmapped: held at zero rotation
        else:
            k = r.targets.index(name)
            if len(r.targets) == 1:
                g = rg_src[r.source]
            else:
                ps = mapped_parent(r.source)
                src_parent_g = eye if ps is None else rg_src[ps]
                L = np.swapaxes(src_parent_g, -1, -2) @ rg_src[r.source]
                g = src_parent_g @ _mat_power(L, float(sum(r.weights[:k + 1])))
        target_global[b] = g
        if b > 0:
            local[:, b - 1] = np.swapaxes(parent_g, -1, -2) @ g
    return target_global[0], local, gpos, grot


def retarget(motion: BvhMotion, jmap: JointMap, *, name: str | None = None, meta: dict[str, str] | None = None,
             refine: RefineOptions | None = RefineOptions(), height_offset: bool = True) -> RetargetResult:
    """Retarget a BVH motion to the humanoid (see the module docstring). ``refine=None`` skips step 4."""
    name = name or Path(motion.source).stem
    root_R, local_R, gpos, grot = transfer_rotations(motion, jmap)
    scale = source_scale(motion, jmap)
    T = motion.num_frames
    bodies = tuple(b for b in sk.BODY_NAMES if b in jmap.positions)
    kidx = np.array([sk.BODY_INDEX[b] for b in bodies])
    src = np.stack([gpos[:, motion.index(jmap.positions[b])] for b in bodies], axis=1) * scale  # (T, K, 3)
    fit = src.copy()  # what the refinement fits: the [positions] joints, or the map's [fit_points]
    if jmap.fit_points:
        align = rest_alignment(motion, jmap)
        for b, (j, fr, off) in jmap.fit_points.items():
            fi = motion.index(fr)
            rg = grot[:, fi] @ align[fr].T  # that joint's rotation in our body frames (as the transfer poses it)
            fit[:, bodies.index(b)] = gpos[:, motion.index(j)] * scale + rg @ np.asarray(off)
    root_pos = fit[:, bodies.index(jmap.root)].copy()
    lq = rot.mat_to_quat(local_R)
    hinges = local_quat_to_hinges(lq)
    hinges0 = hinges.copy()
    pos0, _, _ = fk_numpy(root_pos, root_R, hinges)
    err0 = np.linalg.norm(pos0[:, kidx] - src, axis=-1)
    if refine is not None and refine.iterations > 0:
        w = np.array([jmap.position_weights.get(b, 1.0) for b in bodies])
        root_pos, root_R, hinges = refine_positions(root_pos, root_R, hinges0, kidx, fit, w, refine)
        pos1, _, _ = fk_numpy(root_pos, root_R, hinges)
        err1 = np.linalg.norm(pos1[:, kidx] - src, axis=-1)
    else:
        pos1, err1 = pos0, err0
    err_fit = np.linalg.norm(pos1[:, kidx] - fit, axis=-1)
    root_quat = rot.mat_to_quat(root_R)
    meta = dict(meta or {})
    meta.setdefault("source", str(motion.source))
    meta.setdefault("joint_map", jmap.name)
    meta["scale"] = f"{scale:.6f}"
    clip = MotionClip.from_hinges(name, motion.fps, root_pos, root_quat, hinges, meta)
    dz = 0.0
    if height_offset:
        dz = floor_offset(clip)
        if dz != 0.0:
            clip = clip.with_root_offset([0.0, 0.0, dz])
            src = src + np.array([0.0, 0.0, dz])
    clip.meta["height_offset"] = f"{dz:.6f}"
    return RetargetResult(clip, scale, dz, err0, err1, bodies, src, hinges0, err_fit)


def refine_positions(root_pos: np.ndarray, root_R: np.ndarray, hinges0: np.ndarray, kidx: np.ndarray,
                     target: np.ndarray, weights: np.ndarray, opt: RefineOptions, *, chunk: int = 512
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Levenberg-Marquardt on (root pos 3, root rotation 3, hinges 69) per frame, all frames at once.

    Minimises, per frame, sum_k w_k |p_k - target_k|^2 + prior_j |q - q0|^2 (``trunk_prior`` on the
    spine, neck, head and clavicles) + root_prior |log(R R0^T)|^2 + limit_weight |limit violation|^2
    + s_j |q - m|^2, where m is the triangular-weighted mean of the previous iterate's hinges over
    ``smooth_radius`` frames on each side (a Jacobi sweep, so frames stay independent and
    vectorised) and s_j is ``smooth`` on the arm joints, ``smooth_base`` elsewhere.  Near gimbal
    lock (a middle angle near +-90 deg) that term trades a little of the unobserved twist for
    hinge trajectories without jumps.  A frame's step is kept only where it lowers that frame's
    cost (else its damping grows tenfold).  Frames go in chunks of ``chunk`` (memory).
    """
    T = hinges0.shape[0]
    rp, R, q = root_pos.copy(), root_R.copy(), hinges0.copy()
    R0 = root_R.copy()
    mu = np.full(T, opt.damping)
    sw = np.sqrt(weights)[None, :, None]
    arm = np.repeat([b.split("_", 1)[-1] in ("Thorax", "Shoulder", "Elbow", "Wrist", "Hand") for b in sk.JOINT_BODIES], 3)
    for _ in range(opt.iterations):
        if (opt.smooth > 0 or opt.smooth_base > 0) and T > 2:
            m = _neighbour_mean(q, opt.smooth_radius)
            sm = np.broadcast_to(np.where(arm, opt.smooth, opt.smooth_base), q.shape)
        else:
            m, sm = None, None
        for s in range(0, T, chunk):
            e = min(T, s + chunk)
            rp[s:e], R[s:e], q[s:e], mu[s:e] = _lm_step(
                rp[s:e], R[s:e], q[s:e], R0[s:e], hinges0[s:e], None if m is None else (m[s:e], sm[s:e]),
                kidx, target[s:e], sw, mu[s:e], opt)
    return rp, R, q


_TRUNK = np.repeat([b in ("Torso", "Spine", "Chest", "Neck", "Head", "L_Thorax", "R_Thorax") for b in sk.JOINT_BODIES], 3)


def _prior_terms(q: np.ndarray, q0: np.ndarray, opt: "RefineOptions") -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The prior toward the rotation transfer q0: (cost per frame (T,), gradient (T,69), Gauss-Newton
    diagonal (T,69)).  The trunk's hinges (spine, neck, head, clavicles: their rotations come straight
    from the source; positions alone would fold the spine to make up for proportions) pay
    ``trunk_prior`` on the part of |q - q0| beyond ``trunk_free`` (0 by default: the whole
    deviation) and ``prior`` on the rest; every other hinge pays ``prior`` |q - q0|^2."""
    d = q - q0
    exc = np.where(_TRUNK, np.sign(d) * np.maximum(np.abs(d) - opt.trunk_free, 0.0), 0.0)
    inner = np.where(_TRUNK, d - exc, d)
    cost = opt.prior * (inner ** 2).sum(-1) + opt.trunk_prior * (exc ** 2).sum(-1)
    grad = opt.prior * inner + opt.trunk_prior * exc
    diag = np.where(_TRUNK & (np.abs(d) >= opt.trunk_free), opt.trunk_prior, opt.prior)
    return cost, grad, diag


def _neighbour_mean(q: np.ndarray, radius: int) -> np.ndarray:
    """Per frame, the triangular-weighted mean of the hinges of the ``radius`` frames on each side
    (the frame itself excluded; the ends use the frames that exist)."""
    T = q.shape[0]
    acc = np.zeros_like(q)
    wsum = np.zeros((T, 1))
    for d in range(1, radius + 1):
        w = radius + 1 - d
        acc[d:] += w * q[:-d]
        wsum[d:] += w
        acc[:-d] += w * q[d:]
        wsum[:-d] += w
    return acc / wsum


def _refine_cost(rp, R, q, R0, q0, m, kidx, target, sw, opt) -> np.ndarray:
    pos, _, _ = fk_numpy(rp, R, q)
    lo, hi = sk.HINGE_LIMITS[:, 0], sk.HINGE_LIMITS[:, 1]
    c = (((pos[:, kidx] - target) * sw) ** 2).sum(axis=(1, 2))
    c += _prior_terms(q, q0, opt)[0]
    w = rot.quat_to_axis_angle(rot.mat_to_quat(R @ np.swapaxes(R0, -1, -2)))
    c += opt.root_prior * (w ** 2).sum(-1)
    viol = np.where(q > hi, q - hi, np.where(q < lo, q - lo, 0.0))
    c += opt.limit_weight * (viol ** 2).sum(-1)
    if m is not None:
        c += (m[1] * (q - m[0]) ** 2).sum(-1)
    return c


def _lm_step(rp, R, q, R0, q0, m, kidx, target, sw, mu, opt):
    T = q0.shape[0]
    K = len(kidx)
    n = 6 + sk.NUM_HINGES
    lo, hi = sk.HINGE_LIMITS[:, 0], sk.HINGE_LIMITS[:, 1]
    desc = _DESC[1:][:, kidx]  # (23, K): joint j moves target k
    cost = _refine_cost(rp, R, q, R0, q0, m, kidx, target, sw, opt)
    pos, _, axes = fk_numpy(rp, R, q)
    pk = pos[:, kidx]                                        # (T, K, 3)
    r = ((pk - target) * sw).reshape(T, 3 * K)
    J = np.zeros((T, K, 3, n))
    J[:, :, :, 0:3] = np.eye(3)
    J[:, :, :, 3:6] = -_skew(pk - rp[:, None])               # root rotation: dp = w x (p - p_root)
    lever = pk[:, None, :, :] - pos[:, 1:, None, :]          # (T, 23, K, 3) from each joint centre
    cr = np.cross(axes[:, :, None, :, :], lever[:, :, :, None, :])  # (T, 23, K, 3 axes, 3 xyz)
    cr = cr * desc[None, :, :, None, None]
    J[:, :, :, 6:] = np.transpose(cr, (0, 2, 4, 1, 3)).reshape(T, K, 3, sk.NUM_HINGES)
    J = (J * sw[..., None]).reshape(T, 3 * K, n)
    H = np.einsum("tin,tim->tnm", J, J)
    g = np.einsum("tin,ti->tn", J, r)
    e = rot.quat_to_axis_angle(rot.mat_to_quat(R @ np.swapaxes(R0, -1, -2)))
    g[:, 3:6] += opt.root_prior * e
    _, pg, pd = _prior_terms(q, q0, opt)
    g[:, 6:] += pg
    viol = np.where(q > hi, q - hi, np.where(q < lo, q - lo, 0.0))
    g[:, 6:] += opt.limit_weight * viol
    diag = np.zeros((T, n))
    diag[:, 3:6] = opt.root_prior
    diag[:, 6:] = pd + opt.limit_weight * (viol != 0.0)
    if m is not None:
        g[:, 6:] += m[1] * (q - m[0])
        diag[:, 6:] += m[1]
    pending = np.ones(T, dtype=bool)
    rp_b, R_b, q_b = rp, R, q  # the linearisation point
    ii = np.arange(n)
    for _try in range(4):
        Hd = H.copy()
        Hd[:, ii, ii] += diag + mu[:, None] * (1.0 + H[:, ii, ii])
        step = -np.linalg.solve(Hd, g[..., None])[..., 0]
        rp_n = rp_b + step[:, 0:3]
        R_n = rot.quat_to_mat(rot.axis_angle_to_quat(step[:, 3:6])) @ R_b
        q_n = q_b + step[:, 6:]
        cost_n = _refine_cost(rp_n, R_n, q_n, R0, q0, m, kidx, target, sw, opt)
        ok = pending & (cost_n < cost)
        rp = np.where(ok[:, None], rp_n, rp)
        R = np.where(ok[:, None, None], R_n, R)
        q = np.where(ok[:, None], q_n, q)
        cost = np.where(ok, cost_n, cost)
        mu = np.where(ok, np.maximum(mu * 0.3, 1e-7), np.where(pending, mu * 10.0, mu))
        pending &= ~ok
        if not pending.any():
            break
    return rp, R, q, mu


def _skew(v: np.ndarray) -> np.ndarray:
    z = np.zeros(v.shape[:-1])
    x, y, w = v[..., 0], v[..., 1], v[..., 2]
    return np.stack([z, -w, y, w, z, -x, -y, x, z], -1).reshape(v.shape[:-1] + (3, 3))


# --- floor contact ---------------------------------------------------------------------------

def _box_corners(b: sk.BodySpec) -> np.ndarray:
    g = b.geom
    s = np.array(g.size)
    c = np.array([[i, j, k] for i in (-1, 1) for j in (-1, 1) for k in (-1, 1)], dtype=np.float64)
    return np.array(g.pos) + c * s


_FOOT_GEOMS = {side: [(sk.BODY_INDEX[f"{side}_{part}"], _box_corners(sk.BODIES[sk.BODY_INDEX[f"{side}_{part}"]]))
                      for part in ("Ankle", "Toe")] for side in ("L", "R")}


def sole_heights(body_pos: np.ndarray, body_quat: np.ndarray) -> np.ndarray:
    """(T, 2) height of the lowest point of the left and right foot (foot box and toe box corners)."""
    out = []
    for side in ("L", "R"):
        lows = []
        for bi, corners in _FOOT_GEOMS[side]:
            Rb = rot.quat_to_mat(body_quat[:, bi])                        # (T, 3, 3)
            z = body_pos[:, bi, 2:3] + np.einsum("tj,cj->tc", Rb[:, 2, :], corners)
            lows.append(z.min(axis=1))
        out.append(np.minimum(*lows))
    return np.stack(out, axis=1)


def floor_offset(clip: MotionClip, *, contact_percentile: float = 2.0) -> float:
    """Vertical shift putting the feet on the floor: the lower sole's low percentile goes to z = 0,
    never leaving any sole deeper than ``MAX_PENETRATION``."""
    low = sole_heights(clip.body_pos, clip.body_quat).min(axis=1)
    dz = -float(np.percentile(low, contact_percentile))
    dz = max(dz, -float(low.min()) - MAX_PENETRATION + 1e-4)
    return dz


@dataclass(frozen=True)
class FootMetrics:
    sliding_mm_per_frame: float   # DESIGN.md FS of the clip's own foot joints on their own contact frames
    contact_fraction: float       # fraction of foot-joint frames in contact
    max_penetration_mm: float     # deepest sole point below the floor (0 when none)
    mean_penetration_mm: float    # mean depth over frames where a sole is below the floor (0 when none)


FOOT_JOINTS = ("L_Ankle", "L_Toe", "R_Ankle", "R_Toe")


def foot_metrics(clip: MotionClip, *, height: float = 0.05, speed: float = 0.01) -> FootMetrics:
    """Foot figures of a reference motion itself.  Sliding and contact follow DESIGN.md through
    ``sim.metrics`` (a foot joint is in contact when < ``height`` above the floor and moving
    < ``speed`` m/frame; FS = mean horizontal displacement on those frames), so a ground-truth row
    computed later matches; penetration uses the soles (foot and toe boxes), not the joints."""
    from .metrics import contact_mask, foot_sliding

    feet = clip.body_pos[:, [sk.BODY_INDEX[b] for b in FOOT_JOINTS]]
    contact = contact_mask(feet, height=height, speed=speed)
    fs = foot_sliding(feet, contact) if clip.num_frames > 1 else 0.0
    pen = np.clip(-sole_heights(clip.body_pos, clip.body_quat), 0.0, None)
    below = pen[pen > 0]
    return FootMetrics(
        sliding_mm_per_frame=float(fs),
        contact_fraction=float(contact.mean()),
        max_penetration_mm=float(pen.max() * 1000.0),
        mean_penetration_mm=float(below.mean() * 1000.0) if below.size else 0.0,
    )


# --- exporting our own motions as BVH --------------------------------------------------------

def clip_to_bvh(clip: MotionClip, *, up: str = "y", units: str = "cm") -> BvhMotion:
    """The clip as a BVH of our skeleton: root with 6 channels, every other body 3 rotation channels.

    Z-up files use "Xrotation Yrotation Zrotation" (our hinges, in degrees, verbatim).  Y-up files
    (the common convention; (x, y, z)_ours = (z, x, y)_file) use "Zrotation Xrotation Yrotation",
    which carries the same three hinge angles since our x, y, z axes are the file's z, x, y.
    """
    from .bvh import BvhJoint, euler_from_matrix

    M = up_axis_matrix(up)
    s = 1.0 / units_scale(units)
    rot_ch = ("Xrotation", "Yrotation", "Zrotation") if up == "z" else ("Zrotation", "Xrotation", "Yrotation")
    joints = []
    for i, b in enumerate(sk.BODIES):
        off = (M.T @ sk.OFFSETS[i]) * s
        ch = (("Xposition", "Yposition", "Zposition") + rot_ch) if i == 0 else rot_ch
        kids = [c for c in range(sk.NUM_BODIES) if sk.PARENT_INDEX[c] == i]
        joints.append(BvhJoint(b.name, int(sk.PARENT_INDEX[i]), off, ch,
                               end_site=None if kids else np.zeros(3)))
    # reorder depth-first as a writer/reader would see it
    order = []

    def visit(i: int) -> None:
        order.append(i)
        for c in range(sk.NUM_BODIES):
            if sk.PARENT_INDEX[c] == i:
                visit(c)

    visit(0)
    remap = {old: new for new, old in enumerate(order)}
    js = []
    for old in order:
        j = joints[old]
        js.append(BvhJoint(j.name, -1 if j.parent < 0 else remap[j.parent], j.offset, j.channels, j.end_site))
    T = clip.num_frames
    root_file = (clip.root_pos @ M) * s  # M.T applied to row vectors
    Rr = M.T @ rot.quat_to_mat(clip.root_quat) @ M
    root_eul = np.rad2deg(euler_from_matrix(Rr, "".join(c[0] for c in rot_ch)))
    h = np.rad2deg(clip.hinges.reshape(T, sk.NUM_JOINTS, 3))
    cols = []
    for old in order:
        if old == 0:
            cols += [root_file, root_eul]
        else:
            cols.append(h[:, old - 1])  # (a, b, c) about our x, y, z = channel order in both layouts
    frames = np.concatenate(cols, axis=1)
    return BvhMotion(js, 1.0 / clip.fps, frames, source=f"<clip {clip.name}>")


# --- importing files -------------------------------------------------------------------------

def bandai_meta(path: str | Path) -> dict[str, str]:
    """content / style / take from a Bandai-Namco file name ``dataset-N_<content>_<style>_<take>.bvh``."""
    stem = Path(path).stem
    parts = stem.split("_")
    meta = {"source": str(path)}
    if len(parts) == 4 and parts[0].startswith("dataset-"):
        meta.update(dataset=parts[0], content=parts[1], style=parts[2], take=parts[3],
                    licence="CC BY-NC 4.0 (Bandai Namco Research Motiondataset)")
    return meta


def import_bvh(path: str | Path, jmap: JointMap, *, refine: RefineOptions | None = RefineOptions(),
               fps: float | None = 30.0) -> RetargetResult:
    """Read, retarget and (when ``fps`` is given and differs) resample one BVH file."""
    from .bvh import read_bvh

    motion = read_bvh(path)
    res = retarget(motion, jmap, name=Path(path).stem, meta=bandai_meta(path), refine=refine)
    if fps is not None and abs(res.clip.fps - fps) > 1e-3:
        res.clip = res.clip.resample(fps)
    return res


@dataclass
class ImportReport:
    results: list[RetargetResult]
    failures: list[tuple[str, str]]    # (path, error message)
    seconds: float


def import_many(paths: list[Path], jmap: JointMap, *, refine: RefineOptions | None = RefineOptions(),
                fps: float | None = 30.0, progress: bool = True) -> ImportReport:
    """Import many files; a bad file is recorded in ``failures`` and the rest go on."""
    import time

    from tqdm import tqdm

    from .bvh import BvhError
    from .motion import MotionError

    t0 = time.perf_counter()
    results, failures = [], []
    for p in tqdm(paths, desc="import", unit="clip", disable=not progress):
        try:
            results.append(import_bvh(p, jmap, refine=refine, fps=fps))
        except (BvhError, RetargetError, MotionError) as exc:
            failures.append((str(p), str(exc)))
    return ImportReport(results, failures, time.perf_counter() - t0)
