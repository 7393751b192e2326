"""The frozen, versioned physics options. Teachers, students and bundles pin ``PHYSICS_SPEC.version``.

Bump ``version`` whenever any field changes: a bundle trained on one physics spec is refused by
a runtime on another (policies/bundle.py).

Choice (measured in tests/test_humanoid.py and bench/sim.py): MuJoCo's ``implicitfast``
integrator with the PD damping as the position actuator's ``kv`` (so the damping is integrated
implicitly inside ``mj_step``), armature 0.01 on every hinge as DESIGN.md gives it, and four
``mj_step`` substeps of 1/240 s per 1/60 s physics tick (eight per 1/30 s control step).
Measured: at 1/120 s (two substeps) the PD-held standing pose rocks on its foot boxes and
falls within 10 s (pyramidal and elliptic cones, 10 or 20 solver iterations); at 1/240 s it
stands for 15 s from five perturbed starts and lands a 1 m drop upright.  One substep at
1/60 s is unstable outright.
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
    armature: float = 0.01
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
