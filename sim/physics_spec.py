"""The frozen, versioned physics options. Teachers, students and bundles pin ``PHYSICS_SPEC.version``.

Bump ``version`` whenever any field changes: a bundle trained on one physics spec is refused by
a runtime on another (policies/bundle.py).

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
"""

from __future__ import annotations

from dataclasses import asdict, dataclass


@dataclass(frozen=True)
class PhysicsSpec:
    version: int = 1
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
    self_collision: bool = False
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
