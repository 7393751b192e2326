"""Build the MuJoCo humanoid from the skeleton table with ``mujoco.MjSpec`` (no hand-written XML).

``build_model()`` returns a compiled ``MjModel``; ``build_spec()`` the editable spec;
``export_mjcf(path)`` writes the MJCF for inspection (``physhmr sim export-mjcf``).

Model layout (tested in tests/test_humanoid.py):
- body 0 is the world, bodies 1..24 are ``skeleton.BODY_NAMES`` in order;
- qpos = [root pos 3, root quat 4 (w, x, y, z), 69 hinges in ``HINGE_NAMES`` order];
- ctrl = 69 PD targets (rad) for position actuators with kp, kv = kd, force limit = torque limit;
- sensors: per body a world-frame ``framelinvel`` then ``frameangvel`` (24 × 6 values);
- sites: the BlazePose-convention keypoint sites, ``skeleton.SITE_NAMES`` in order.
"""

from __future__ import annotations

from pathlib import Path

import mujoco
import numpy as np

from . import skeleton as sk
from .physics_spec import PHYSICS_SPEC, PhysicsSpec

_INTEGRATORS = {"euler": mujoco.mjtIntegrator.mjINT_EULER, "implicit": mujoco.mjtIntegrator.mjINT_IMPLICIT,
                "implicitfast": mujoco.mjtIntegrator.mjINT_IMPLICITFAST, "rk4": mujoco.mjtIntegrator.mjINT_RK4}
_SOLVERS = {"newton": mujoco.mjtSolver.mjSOL_NEWTON, "cg": mujoco.mjtSolver.mjSOL_CG, "pgs": mujoco.mjtSolver.mjSOL_PGS}
_CONES = {"pyramidal": mujoco.mjtCone.mjCONE_PYRAMIDAL, "elliptic": mujoco.mjtCone.mjCONE_ELLIPTIC}


def build_spec(physics: PhysicsSpec = PHYSICS_SPEC, *, fixed_root: bool = False, floor: bool = True) -> mujoco.MjSpec:
    """The humanoid as an ``MjSpec``.

    fixed_root: weld the pelvis to the world (no free joint) — used by tests that need a
    welded root; never by training or runtime.
    """
    spec = mujoco.MjSpec()
    spec.modelname = "physhmr_humanoid"
    opt = spec.option
    opt.timestep = physics.timestep
    opt.integrator = _INTEGRATORS[physics.integrator]
    opt.solver = _SOLVERS[physics.solver]
    opt.iterations = physics.iterations
    opt.ls_iterations = physics.ls_iterations
    opt.cone = _CONES[physics.cone]
    opt.gravity = [0.0, 0.0, physics.gravity]
    spec.compiler.degree = False
    spec.default.geom.solref = list(physics.contact_solref)
    spec.default.geom.solimp = list(physics.contact_solimp)
    spec.visual.quality.shadowsize = 0

    world = spec.worldbody
    if floor:
        world.add_geom(name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[0, 0, 0.05],
                       friction=[physics.friction, 0.005, 0.0001], contype=1, conaffinity=1,
                       rgba=[0.55, 0.6, 0.65, 1.0])
        world.add_light(name="sun", pos=[0, 0, 4], dir=[0, 0, -1], type=mujoco.mjtLightType.mjLIGHT_DIRECTIONAL, castshadow=0)

    body_contype = 1
    body_conaff = 1 if physics.self_collision else 0
    bodies: dict[str, mujoco.MjsBody] = {}
    start_z = sk.standing_height()
    for b in sk.BODIES:
        parent = world if b.parent is None else bodies[b.parent]
        pos = [0.0, 0.0, start_z] if b.parent is None else list(b.offset)
        body = parent.add_body(name=b.name, pos=pos)
        bodies[b.name] = body
        if b.parent is None:
            if not fixed_root:
                body.add_freejoint(name="root")
        else:
            for ax_i, ax in enumerate(sk.AXES):
                axis = [0.0, 0.0, 0.0]
                axis[ax_i] = 1.0
                lo, hi = np.deg2rad(b.limits_deg[ax_i])
                body.add_joint(name=f"{b.name}_{ax}", type=mujoco.mjtJoint.mjJNT_HINGE, axis=axis,
                               range=[lo, hi], limited=mujoco.mjtLimited.mjLIMITED_TRUE,
                               armature=physics.armature, damping=0.0)
        g = b.geom
        kw = dict(name=f"{b.name}_geom", mass=b.mass, contype=body_contype, conaffinity=body_conaff,
                  friction=[physics.friction, 0.005, 0.0001], rgba=[0.85, 0.55, 0.35, 1.0])
        if g.kind == "box":
            body.add_geom(type=mujoco.mjtGeom.mjGEOM_BOX, size=list(g.size), pos=list(g.pos), **kw)
        elif g.kind == "sphere":
            body.add_geom(type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[g.size[0], 0, 0], pos=list(g.pos), **kw)
        elif g.kind == "capsule":
            body.add_geom(type=mujoco.mjtGeom.mjGEOM_CAPSULE, size=[g.size[0], 0, 0], fromto=list(g.fromto), **kw)
        else:  # pragma: no cover - table is static
            raise ValueError(f"skeleton body {b.name}: unknown geom kind {g.kind!r}")

    for s in sk.SITES:
        bodies[s.body].add_site(name=s.name, pos=list(s.offset), size=[0.012, 0, 0], rgba=[0.1, 0.4, 1.0, 1.0])

    for j, hinge in enumerate(sk.HINGE_NAMES):
        act = spec.add_actuator(name=hinge, target=hinge, trntype=mujoco.mjtTrn.mjTRN_JOINT)
        act.set_to_position(kp=float(sk.HINGE_KP[j]), kv=float(sk.HINGE_KD[j]))
        act.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE
        act.forcerange = [-float(sk.HINGE_TORQUE[j]), float(sk.HINGE_TORQUE[j])]
        act.ctrllimited = mujoco.mjtLimited.mjLIMITED_FALSE

    for b in sk.BODY_NAMES:
        spec.add_sensor(name=f"{b}_linvel", type=mujoco.mjtSensor.mjSENS_FRAMELINVEL,
                        objtype=mujoco.mjtObj.mjOBJ_XBODY, objname=b)
        spec.add_sensor(name=f"{b}_angvel", type=mujoco.mjtSensor.mjSENS_FRAMEANGVEL,
                        objtype=mujoco.mjtObj.mjOBJ_XBODY, objname=b)
    return spec


def build_model(physics: PhysicsSpec = PHYSICS_SPEC, *, fixed_root: bool = False, floor: bool = True) -> mujoco.MjModel:
    return build_spec(physics, fixed_root=fixed_root, floor=floor).compile()


def export_mjcf(path: str | Path, physics: PhysicsSpec = PHYSICS_SPEC) -> Path:
    spec = build_spec(physics)
    spec.compile()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(spec.to_xml())
    return path


# qpos/qvel layout helpers for the free-root model
ROOT_POS = slice(0, 3)
ROOT_QUAT = slice(3, 7)
HINGE_QPOS = slice(7, 7 + sk.NUM_HINGES)
HINGE_QVEL = slice(6, 6 + sk.NUM_HINGES)
NQ = 7 + sk.NUM_HINGES
NV = 6 + sk.NUM_HINGES


def body_ids(model: mujoco.MjModel) -> np.ndarray:
    """MuJoCo body ids of ``BODY_NAMES`` (1..24 in our layout; asserted by tests)."""
    return np.array([model.body(n).id for n in sk.BODY_NAMES], dtype=np.int64)


def site_ids(model: mujoco.MjModel) -> np.ndarray:
    return np.array([model.site(n).id for n in sk.SITE_NAMES], dtype=np.int64)
