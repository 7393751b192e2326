"""The one versioned definition of every observation group (names, sizes, order, frames).

Training and runtime both build observations through ``sim/observations.py``, which lays them
out exactly as declared here; every exported bundle writes ``OBS_SPEC_VERSION`` and the group
layouts into its manifest, and the runtime refuses a bundle whose spec differs.

Bump ``OBS_SPEC_VERSION`` whenever any layout below changes.

Frames: "heading" = the root's yaw-only frame (z up, x along the root's forward axis projected
on the floor), positions relative to the root; "world" = Z-up world.  Rotations are 6-D
(first two columns of the rotation matrix).  Group-major order inside a group, as PHC.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass

from . import skeleton as sk

OBS_SPEC_VERSION = 1
FEATURE_DIM = 128
"""Size of the causal encoder's feature F_t in the student observation."""
AMP_WINDOW = 10
"""AMP discriminator window (frames at 30 Hz)."""

NB = sk.NUM_BODIES
NR = len(sk.RAY_SITE_NAMES)


@dataclass(frozen=True)
class Field:
    name: str
    size: int
    frame: str
    doc: str


@dataclass(frozen=True)
class ObsGroup:
    name: str
    fields: tuple[Field, ...]

    @property
    def size(self) -> int:
        return sum(f.size for f in self.fields)

    def slices(self) -> dict[str, slice]:
        out, i = {}, 0
        for f in self.fields:
            out[f.name] = slice(i, i + f.size)
            i += f.size
        return out

    def names(self) -> list[str]:
        return [f.name for f in self.fields]

    def to_dict(self) -> dict:
        return {"name": self.name, "size": self.size,
                "fields": [{"name": f.name, "size": f.size, "frame": f.frame} for f in self.fields]}


SELF = ObsGroup("self", (
    Field("root_height", 1, "world", "pelvis height above the floor"),
    Field("body_pos", (NB - 1) * 3, "heading", "23 non-root body positions relative to the root"),
    Field("body_rot", NB * 6, "heading", "24 body rotations, 6-D"),
    Field("body_vel", NB * 3, "heading", "24 body linear velocities"),
    Field("body_angvel", NB * 3, "heading", "24 body angular velocities"),
))

TASK = ObsGroup("task", (
    Field("diff_body_pos", NB * 3, "heading", "reference minus simulated body positions"),
    Field("diff_body_rot", NB * 6, "heading", "ref_rot * sim_rot^-1, conjugated into the heading frame, 6-D"),
    Field("diff_body_vel", NB * 3, "heading", "reference minus simulated linear velocities"),
    Field("diff_body_angvel", NB * 3, "heading", "reference minus simulated angular velocities"),
    Field("ref_body_pos", NB * 3, "heading", "reference body positions relative to the simulated root"),
    Field("ref_body_rot", NB * 6, "heading", "reference body rotations in the simulated heading frame, 6-D"),
))

TEACHER = ObsGroup("teacher", SELF.fields + TASK.fields)

STUDENT = ObsGroup("student", SELF.fields + (
    Field("feature", FEATURE_DIM, "-", "causal encoder feature F_t"),
    Field("delta_root_rot", 6, "world", "tau_t^-1 * tau_bar_{t+1}: predicted next root rotation relative to the current, 6-D"),
    Field("rays", NR * 3, "heading", "perpendicular displacement from 12 keypoint sites to their camera rays"),
    Field("ray_conf", NR, "-", "keypoint confidences of the 12 rays"),
))

AMP_FRAME = ObsGroup("amp_frame", (
    Field("root_height", 1, "world", "pelvis height"),
    Field("root_rot", 6, "heading", "root rotation in its heading frame, 6-D"),
    Field("root_vel", 3, "heading", "root linear velocity"),
    Field("root_angvel", 3, "heading", "root angular velocity"),
    Field("hinge_pos", sk.NUM_HINGES, "-", "69 hinge angles"),
    Field("hinge_vel", sk.NUM_HINGES, "-", "69 hinge velocities"),
    Field("key_body_pos", len(sk.AMP_KEY_BODIES) * 3, "root", "hands and feet relative to the root, root frame"),
))

GROUPS: dict[str, ObsGroup] = {g.name: g for g in (SELF, TASK, TEACHER, STUDENT, AMP_FRAME)}

assert SELF.size == 358, SELF.size
assert TASK.size == 576, TASK.size
assert TEACHER.size == 934, TEACHER.size


def spec_dict() -> dict:
    return {"version": OBS_SPEC_VERSION, "feature_dim": FEATURE_DIM, "amp_window": AMP_WINDOW,
            "body_names": list(sk.BODY_NAMES), "hinge_names": list(sk.HINGE_NAMES),
            "ray_sites": list(sk.RAY_SITE_NAMES),
            "groups": {k: g.to_dict() for k, g in GROUPS.items()}}


def spec_hash() -> str:
    return hashlib.sha256(json.dumps(spec_dict(), sort_keys=True).encode()).hexdigest()[:16]
