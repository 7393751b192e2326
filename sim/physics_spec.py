"""The frozen, versioned physics options. Teachers, students and bundles pin ``PHYSICS_SPEC.version``.

Bump ``version`` whenever any field changes: a bundle trained on one physics spec is refused by
a runtime on another (policies/bundle.py), unless the new spec names the old version in
``loads_versions`` after its policies were measured again under the new one.

Choice (measured in tests/test_humanoid.py and bench/sim.py): MuJoCo's ``implicitfast``
integrator with the PD damping as the position actuator's ``kv`` (so the damping is integrated
implicitly inside ``mj_step``), armature 0.02 on every hinge (PHC's Isaac Gym value; DESIGN.md's
table says 0.01) and four ``mj_step`` substeps of 1/240 s per 1/60 s physics tick (eight per
1/30 s control step).  Measured on 32 humanoids driven by random targets (±0.3 action units
re-drawn every control step, 150 steps), and on a PD-held standing pose:

| substeps × armature | diverged sims | stands 10 s | control steps/s (32 envs, 2 threads) |
|---|---:|---|---:|
| 2 × 0.01 | many | no (rocks on its feet, falls) | — |
| 4 × 0.01 | 142 | yes | ~2.9 k |
| 1 × 0.02 | 598 | no | ~6.5 k |
| 2 × 0.02 | 277 | yes | ~4.8 k |
| **4 × 0.02** | **0** | **yes, and lands a 1 m drop** | **~2.9 k** |

The divergences at armature 0.01 come from the spine chain (Torso/Spine/Chest at kp 1000
under torque-limited steps), not from contacts (they happen without a floor too).  The step
responses stay within 20 % of continuous PD on the design's 0.01-armature model (tested).

Version 2 (session 22): contacts with a 0.01 s time constant (``contact_solref``; MuJoCo's default,
version 1's, is 0.02 s).  MuJoCo's soft contact lets a body sink in proportion to its time constant
when it lands: at 0.02 s the feet went 4-18 mm into the floor on every step of a walk (the lowest
foot-box corner below -3 mm on 60 % of the frames, below -8 mm on 20 %), and the toe joint's height
on the stance frames varied with it — the walk HV of the student was 12.0 mm² against the mocap's
0.5.  At 0.01 s (2.4 simulation steps; MuJoCo wants at least 2) the same policies, not retrained,
score HV 3.8 on the 138 test-walk runs (docs/student.md, session 22); a 1.5 m/s feet-first landing
sinks 5 mm instead of 12 (tests/test_humanoid.py).  The static sink of a standing pose is < 1 mm
either way (it is set by ``contact_solimp``, unchanged).  Bundles of version 1 load (``loads_versions``):
version 2 changes nothing but the contact time constant, and they were measured again under it.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass


@dataclass(frozen=True)
class PhysicsSpec:
    version: int = 2
    physics_hz: float = 60.0
    """Rate of the physics tick the design talks about (DESIGN.md: 60 Hz physics)."""
    control_hz: float = 30.0
    """Policy rate. ``physics_hz / control_hz`` physics ticks per control step."""
    substeps: int = 4
    """``mj_step`` calls per physics tick; ``opt.timestep = 1 / (physics_hz * substeps)``."""
    integrator: str = "implicitfast"
    solver: str = "newton"
    iterations: int = 10
    ls_iterations: int = 10
    cone: str = "pyramidal"
    friction: float = 1.0
    """Sliding friction of the floor (and of body geoms, which MuJoCo combines by max)."""
    armature: float = 0.02
    contact_solref: tuple = (0.01, 1.0)
    """MuJoCo ``solref`` (time constant s, damping ratio) of every geom's contacts (the floor's included);
    version 1 had MuJoCo's default (0.02, 1)."""
    contact_solimp: tuple = (0.9, 0.95, 0.001, 0.5, 2.0)
    """MuJoCo ``solimp`` (dmin, dmax, width m, midpoint, power) of every geom's contacts."""
    self_collision: bool = False
    loads_versions: tuple = (1,)
    """Earlier versions whose bundles this spec still loads (measured again under it)."""
    gravity: float = -9.81

    @property
    def timestep(self) -> float:
        return 1.0 / (self.physics_hz * self.substeps)

    @property
    def steps_per_control(self) -> int:
        """``mj_step`` calls per control step."""
        n = self.physics_hz / self.control_hz
        if abs(n - round(n)) > 1e-9:
            raise ValueError(f"physics_hz {self.physics_hz} is not a multiple of control_hz {self.control_hz}")
        return int(round(n)) * self.substeps

    @property
    def control_dt(self) -> float:
        return 1.0 / self.control_hz

    def to_dict(self) -> dict:
        d = asdict(self)
        d["timestep"] = self.timestep
        return d


PHYSICS_SPEC = PhysicsSpec()
