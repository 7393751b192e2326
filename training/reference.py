"""Reference motion storage for imitation: all clips concatenated, indexed by (clip, frame).

Built from MotionClips at the control rate (30 fps).  Holds world-frame body states for the
task observation and reward, hinge angles/velocities for residual targets and reference-state
initialisation.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from physhmr.sim.observations import BodyState
from physhmr.sim.physics_spec import PHYSICS_SPEC


@dataclass
class ReferenceBank:
    names: list[str]
    contents: list[str]
    starts: np.ndarray   # (C,) first global frame of each clip
    lengths: np.ndarray  # (C,)
    body_pos: np.ndarray  # (F, 24, 3)
    body_quat: np.ndarray
    body_vel: np.ndarray
    body_angvel: np.ndarray
    hinges: np.ndarray   # (F, 69)
    dof_vel: np.ndarray  # (F, 69)
    grafted: np.ndarray
    """(C,) bool: the clip was made by :func:`sim.motion.graft_arms` (its meta names a ``graft_base``)."""

    @classmethod
    def from_clips(cls, clips) -> "ReferenceBank":
        clips = list(clips)
        if not clips:
            raise ValueError("ReferenceBank: no clips")
        fps = PHYSICS_SPEC.control_hz
        for c in clips:
            if abs(float(c.fps) - fps) > 1e-3 * fps:
                raise ValueError(f"ReferenceBank: clip {c.name!r} is at {c.fps} fps; resample to {fps} first")
            if len(c.hinges) < 3:
                raise ValueError(f"ReferenceBank: clip {c.name!r} has only {len(c.hinges)} frames")
        lengths = np.array([len(c.hinges) for c in clips], dtype=np.int64)
        starts = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int64)
        cat = lambda a: np.concatenate([np.asarray(getattr(c, a), np.float64) for c in clips], axis=0)  # noqa: E731
        metas = [getattr(c, "meta", None) or {} for c in clips]
        contents = [str(m.get("content", "")) for m in metas]
        grafted = np.array(["graft_base" in m for m in metas], bool)
        return cls(names=[c.name for c in clips], contents=contents, starts=starts, lengths=lengths, grafted=grafted,
                   body_pos=cat("body_pos"), body_quat=cat("body_quat"), body_vel=cat("body_vel"),
                   body_angvel=cat("body_angvel"), hinges=cat("hinges"), dof_vel=cat("dof_vel"))

    @property
    def num_clips(self) -> int:
        return len(self.names)

    def index(self, clip: np.ndarray, frame: np.ndarray) -> np.ndarray:
        return self.starts[clip] + np.minimum(frame, self.lengths[clip] - 1)

    def state(self, gidx: np.ndarray) -> BodyState:
        return BodyState(self.body_pos[gidx], self.body_quat[gidx], self.body_vel[gidx], self.body_angvel[gidx])

    def clip_ids_with_prefixes(self, prefixes) -> np.ndarray:
        prefixes = tuple(prefixes)
        return np.array([i for i, c in enumerate(self.contents) if c.startswith(prefixes)], dtype=np.int64)
