"""Rig files: one TOML per physical rig, loaded into typed, validated dataclasses.

A rig file names the bus, the safety timings, optional per-limb IK groups, and one
``[[joint]]`` table per motor.  Every error names the file, the field and the bad value.

Joint angles live in *joint space* (rad, the rig's own kinematic convention, limits apply
here).  A motor sees ``motor = offset + sign * gear * joint`` (rad at the motor shaft);
drivers convert that to ticks (Dynamixel) or to the MIT position range (CAN motors).

Schema (see ``drivers/rigs/*.toml`` for full examples)::

    [rig]      name, bus = "dynamixel" | "can_mit", port (serial path or CAN channel),
               baud (bps / CAN bitrate), rate_hz (driver loop), interface (CAN only),
               realtime_priority (0 = normal scheduling, 1..99 = SCHED_FIFO for the control thread)
    [safety]   ramp_s, hold_after_ms, safe_after_ms, stale_after_ms, motor_watchdog_ms,
               safe_mode = "torque_off" | "damping", damping_kd
    [dynamixel] return_delay_us, latency_timer_ms, read_timeout_ms        (Dynamixel only)
    [mit_models.NAME] p_max, v_max, t_max, kp_max, kd_max                  (CAN only)
    [[limb]]   name, kind = "arm4", side = "left" | "right", frame, upper = [A, B], lower = [B, C]
    [[joint]]  name, source, id, model, sign, offset_deg, gear, limits_deg,
               max_velocity_deg_s, kp, kd, max_torque, master_id (CAN only)

``source`` is one of::

    { hinge = "L_Knee_y" }                                      direct mapping of one hinge
    { rotation = "Head", relative_to = "Chest", order = "zyx", axis = "z" }
                                                                 one angle of a body's rotation
                                                                 re-decomposed in the rig's axis order
    { limb = "left_arm", dof = "elbow" }                         per-limb IK from body directions
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from physhmr.sim import skeleton as sk

from . import dynamixel_tables as dxt

BUS_TYPES = ("dynamixel", "can_mit")
SAFE_MODES = ("torque_off", "damping")
LIMB_KINDS = {"arm4": ("shoulder_pitch", "shoulder_roll", "shoulder_yaw", "elbow")}
EULER_ORDERS = ("xyz", "yzx", "zxy", "xzy", "zyx", "yxz")
CAN_INTERFACES = ("socketcan", "virtual", "pcan", "slcan", "gs_usb", "kvaser", "vector")
MAX_CAN_BUS_LOAD = 0.70
# Worst-case bits of a standard-id classic CAN frame with 8 data bytes: 47 framing + 64 data
# + 24 stuff bits (one per 4 bits of the 98 stuffable bits) + 3 interframe bits.
CAN_FRAME_BITS = 47 + 64 + 24 + 3


class RigConfigError(ValueError):
    """A rig file is malformed; the message names the file, field and value."""


@dataclass(frozen=True)
class HingeSource:
    hinge: str
    index: int  # into HINGE_NAMES


@dataclass(frozen=True)
class RotationSource:
    body: str
    relative_to: str
    order: str
    axis: str


@dataclass(frozen=True)
class LimbSource:
    limb: str
    dof: str


Source = HingeSource | RotationSource | LimbSource


@dataclass(frozen=True)
class LimbConfig:
    name: str
    kind: str
    side: str  # "left" | "right"
    frame: str  # body whose frame the directions are expressed in
    upper: tuple[str, str]
    lower: tuple[str, str]


@dataclass(frozen=True)
class MitModel:
    name: str
    p_max: float  # rad, symmetric range [-p_max, p_max]
    v_max: float  # rad/s
    t_max: float  # N·m
    kp_max: float  # N·m/rad, range [0, kp_max]
    kd_max: float  # N·m·s/rad, range [0, kd_max]


@dataclass(frozen=True)
class JointConfig:
    name: str
    source: Source
    id: int
    model: str
    sign: float
    offset: float  # rad at the motor
    gear: float
    lower: float  # joint-space limit, rad
    upper: float
    max_velocity: float  # joint-space, rad/s
    kp: float  # Dynamixel: Position P gain register; MIT: N·m/rad at the motor
    kd: float  # Dynamixel: Position D gain register; MIT: N·m·s/rad at the motor
    max_torque: float  # MIT only: feed-forward torque clamp, N·m (0 for Dynamixel)
    master_id: int  # MIT only: feedback arbitration id (0 for Dynamixel)

    def to_motor(self, q):
        return self.offset + self.sign * self.gear * q

    def from_motor(self, m):
        return (m - self.offset) / (self.sign * self.gear)


@dataclass(frozen=True)
class SafetyConfig:
    ramp_s: float = 2.0
    hold_after_ms: float = 100.0
    safe_after_ms: float = 500.0
    stale_after_ms: float = 100.0
    motor_watchdog_ms: float = 100.0
    safe_mode: str = "torque_off"
    damping_kd: float = 1.0


@dataclass(frozen=True)
class DynamixelConfig:
    return_delay_us: int = 0
    latency_timer_ms: float = 1.0
    read_timeout_ms: float = 8.0


@dataclass(frozen=True)
class RigConfig:
    path: str
    name: str
    bus: str
    port: str
    baud: int
    rate_hz: float
    interface: str
    safety: SafetyConfig
    dynamixel: DynamixelConfig | None
    mit_models: dict[str, MitModel]
    limbs: dict[str, LimbConfig]
    joints: tuple[JointConfig, ...]
    realtime_priority: int = 0  # > 0: the control thread asks for SCHED_FIFO at this priority

    @property
    def joint_names(self) -> tuple[str, ...]:
        return tuple(j.name for j in self.joints)

    def can_bus_load(self, rate_hz: float | None = None) -> float:
        """Fraction of the CAN bitrate one command + one reply per motor per cycle uses."""
        r = self.rate_hz if rate_hz is None else rate_hz
        return r * 2 * len(self.joints) * CAN_FRAME_BITS / self.baud

    def dynamixel_cycle_s(self, baud: int | None = None, return_delay_us: float | None = None) -> float:
        """Wire time of one sync write (goal position) + one sync read (current..position)."""
        b = self.baud if baud is None else baud
        rd = (self.dynamixel.return_delay_us if self.dynamixel else 0) if return_delay_us is None else return_delay_us
        n = len(self.joints)
        write = dxt.sync_write_len(n, 4)
        read_req = dxt.sync_read_len(n)
        replies = n * dxt.status_len(dxt.READ_BLOCK_LEN)
        return (write + read_req + replies) * 10.0 / b + n * rd * 1e-6

    def with_port(self, port: str, interface: str | None = None) -> "RigConfig":
        from dataclasses import replace
        return replace(self, port=port, interface=self.interface if interface is None else interface)


# --- parsing helpers ---------------------------------------------------------------------

class _Ctx:
    def __init__(self, path: str):
        self.path = path

    def err(self, where: str, value: Any, why: str) -> RigConfigError:
        return RigConfigError(f"{self.path}: {where} = {value!r}: {why}")

    def get(self, table: dict, key: str, where: str, kind, default=..., *, positive=False, nonneg=False):
        full = f"{where}.{key}" if where else key
        if key not in table:
            if default is ...:
                raise RigConfigError(f"{self.path}: {full} is missing")
            return default
        v = table[key]
        if kind is float:
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                raise self.err(full, v, "expected a number")
            v = float(v)
            if not math.isfinite(v):
                raise self.err(full, v, "must be finite")
        elif kind is int:
            if isinstance(v, bool) or not isinstance(v, int):
                raise self.err(full, v, "expected an integer")
        elif kind is str:
            if not isinstance(v, str) or not v:
                raise self.err(full, v, "expected a non-empty string")
        if positive and not v > 0:
            raise self.err(full, v, "must be > 0")
        if nonneg and not v >= 0:
            raise self.err(full, v, "must be >= 0")
        return v

    def unknown(self, table: dict, allowed: set, where: str):
        extra = sorted(set(table) - allowed)
        if extra:
            raise RigConfigError(f"{self.path}: {where} has unknown field(s) {extra}; allowed: {sorted(allowed)}")


def _parse_source(c: _Ctx, raw: Any, where: str, limbs: dict[str, LimbConfig]) -> Source:
    if not isinstance(raw, dict):
        raise c.err(where, raw, "expected a table like { hinge = \"L_Knee_y\" }")
    if "hinge" in raw:
        c.unknown(raw, {"hinge"}, where)
        h = raw["hinge"]
        if h not in sk.HINGE_NAMES:
            raise c.err(f"{where}.hinge", h, f"not a humanoid hinge (e.g. {sk.HINGE_NAMES[0]!r}, ..., "
                                            f"{sk.HINGE_NAMES[-1]!r})")
        return HingeSource(h, sk.HINGE_NAMES.index(h))
    if "rotation" in raw:
        c.unknown(raw, {"rotation", "relative_to", "order", "axis"}, where)
        body = raw["rotation"]
        rel = raw.get("relative_to")
        if body not in sk.BODY_NAMES:
            raise c.err(f"{where}.rotation", body, f"not a humanoid body; one of {list(sk.BODY_NAMES)}")
        if rel is None:
            rel = sk.BODIES[sk.BODY_INDEX[body]].parent
            if rel is None:
                raise c.err(f"{where}.rotation", body, "the pelvis has no parent; give relative_to")
        if rel not in sk.BODY_NAMES:
            raise c.err(f"{where}.relative_to", rel, f"not a humanoid body; one of {list(sk.BODY_NAMES)}")
        order = raw.get("order", "xyz")
        if order not in EULER_ORDERS:
            raise c.err(f"{where}.order", order, f"expected one of {list(EULER_ORDERS)}")
        axis = raw.get("axis")
        if axis not in ("x", "y", "z"):
            raise c.err(f"{where}.axis", axis, "expected 'x', 'y' or 'z'")
        return RotationSource(body, rel, order, axis)
    if "limb" in raw:
        c.unknown(raw, {"limb", "dof"}, where)
        name = raw["limb"]
        if name not in limbs:
            raise c.err(f"{where}.limb", name, f"no [[limb]] with that name; defined: {sorted(limbs)}")
        dofs = LIMB_KINDS[limbs[name].kind]
        if raw.get("dof") not in dofs:
            raise c.err(f"{where}.dof", raw.get("dof"), f"limb kind {limbs[name].kind!r} has dofs {list(dofs)}")
        return LimbSource(name, raw["dof"])
    raise c.err(where, raw, "expected one of the keys 'hinge', 'rotation' or 'limb'")


def _parse_limb(c: _Ctx, raw: Any, i: int) -> LimbConfig:
    where = f"limb[{i}]"
    if not isinstance(raw, dict):
        raise c.err(where, raw, "expected a table")
    c.unknown(raw, {"name", "kind", "side", "frame", "upper", "lower"}, where)
    name = c.get(raw, "name", where, str)
    where = f"limb[{i}] '{name}'"
    kind = c.get(raw, "kind", where, str)
    if kind not in LIMB_KINDS:
        raise c.err(f"{where}.kind", kind, f"expected one of {sorted(LIMB_KINDS)}")
    side = c.get(raw, "side", where, str)
    if side not in ("left", "right"):
        raise c.err(f"{where}.side", side, "expected 'left' or 'right'")
    frame = c.get(raw, "frame", where, str)
    if frame not in sk.BODY_NAMES:
        raise c.err(f"{where}.frame", frame, f"not a humanoid body; one of {list(sk.BODY_NAMES)}")
    pair = {}
    for key in ("upper", "lower"):
        v = raw.get(key)
        if not (isinstance(v, list) and len(v) == 2 and all(b in sk.BODY_NAMES for b in v) and v[0] != v[1]):
            raise c.err(f"{where}.{key}", v, "expected two different humanoid body names [from, to]")
        pair[key] = (v[0], v[1])
    return LimbConfig(name, kind, side, frame, pair["upper"], pair["lower"])


def _parse_mit_models(c: _Ctx, raw: Any) -> dict[str, MitModel]:
    if not isinstance(raw, dict) or not raw:
        raise c.err("mit_models", raw, "a CAN rig needs [mit_models.NAME] tables with p_max, v_max, t_max, kp_max, kd_max")
    out = {}
    for name, t in raw.items():
        where = f"mit_models.{name}"
        if not isinstance(t, dict):
            raise c.err(where, t, "expected a table")
        c.unknown(t, {"p_max", "v_max", "t_max", "kp_max", "kd_max"}, where)
        out[name] = MitModel(name, *(c.get(t, k, where, float, positive=True)
                                     for k in ("p_max", "v_max", "t_max", "kp_max", "kd_max")))
    return out


def load_rig(path: str | Path) -> RigConfig:
    """Read and validate a rig file; raises :class:`RigConfigError` naming file, field and value."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as e:
        raise RigConfigError(f"{path}: cannot read rig file: {e.strerror or e}") from None
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise RigConfigError(f"{path}: not valid TOML: {e}") from None
    return parse_rig(raw, str(path))


def parse_rig(raw: dict, path: str = "<rig>") -> RigConfig:
    c = _Ctx(path)
    c.unknown(raw, {"rig", "safety", "dynamixel", "mit_models", "limb", "joint"}, "top level")
    rig = raw.get("rig")
    if not isinstance(rig, dict):
        raise RigConfigError(f"{path}: [rig] table is missing")
    c.unknown(rig, {"name", "bus", "port", "baud", "rate_hz", "interface", "realtime_priority"}, "rig")
    name = c.get(rig, "name", "rig", str)
    bus = c.get(rig, "bus", "rig", str)
    if bus not in BUS_TYPES:
        raise c.err("rig.bus", bus, f"expected one of {list(BUS_TYPES)}")
    port = c.get(rig, "port", "rig", str)
    baud = c.get(rig, "baud", "rig", int, positive=True)
    rate_hz = c.get(rig, "rate_hz", "rig", float, 100.0 if bus == "dynamixel" else 200.0, positive=True)
    if rate_hz < 30.0 or rate_hz > 1000.0:
        raise c.err("rig.rate_hz", rate_hz, "must be in [30, 1000] Hz (the runtime sends 30 Hz targets)")
    rt_prio = c.get(rig, "realtime_priority", "rig", int, 0, nonneg=True)
    if rt_prio > 99:
        raise c.err("rig.realtime_priority", rt_prio, "SCHED_FIFO priorities are 1..99 (0 = normal scheduling)")
    interface = ""
    if bus == "dynamixel":
        if baud not in dxt.BAUD_INDEX:
            raise c.err("rig.baud", baud, f"not a Dynamixel X baud rate; one of {sorted(dxt.BAUD_INDEX)}")
    else:
        interface = c.get(rig, "interface", "rig", str, "socketcan")
        if interface not in CAN_INTERFACES:
            raise c.err("rig.interface", interface, f"expected one of {list(CAN_INTERFACES)}")
        if baud > 1_000_000:
            raise c.err("rig.baud", baud, "classic CAN bitrate is at most 1 000 000 bit/s")

    sraw = raw.get("safety", {})
    if not isinstance(sraw, dict):
        raise c.err("safety", sraw, "expected a table")
    c.unknown(sraw, {f for f in SafetyConfig.__dataclass_fields__}, "safety")
    d = SafetyConfig()
    safety = SafetyConfig(
        ramp_s=c.get(sraw, "ramp_s", "safety", float, d.ramp_s, positive=True),
        hold_after_ms=c.get(sraw, "hold_after_ms", "safety", float, d.hold_after_ms, positive=True),
        safe_after_ms=c.get(sraw, "safe_after_ms", "safety", float, d.safe_after_ms, positive=True),
        stale_after_ms=c.get(sraw, "stale_after_ms", "safety", float, d.stale_after_ms, positive=True),
        motor_watchdog_ms=c.get(sraw, "motor_watchdog_ms", "safety", float, d.motor_watchdog_ms, positive=True),
        safe_mode=c.get(sraw, "safe_mode", "safety", str, "torque_off" if bus == "dynamixel" else "damping"),
        damping_kd=c.get(sraw, "damping_kd", "safety", float, d.damping_kd, nonneg=True),
    )
    if safety.safe_mode not in SAFE_MODES:
        raise c.err("safety.safe_mode", safety.safe_mode, f"expected one of {list(SAFE_MODES)}")
    if bus == "dynamixel" and safety.safe_mode == "damping":
        raise c.err("safety.safe_mode", "damping", "Dynamixel rigs in position mode have no kp=0 damping; use 'torque_off'")
    if safety.safe_after_ms <= safety.hold_after_ms:
        raise c.err("safety.safe_after_ms", safety.safe_after_ms,
                    f"must be larger than hold_after_ms ({safety.hold_after_ms}): hold first, then the safe state")
    if bus == "dynamixel":
        wd = safety.motor_watchdog_ms
        if wd % dxt.BUS_WATCHDOG_UNIT_MS or not 1 <= wd / dxt.BUS_WATCHDOG_UNIT_MS <= 127:
            raise c.err("safety.motor_watchdog_ms", wd,
                        f"the Dynamixel Bus Watchdog counts {dxt.BUS_WATCHDOG_UNIT_MS:g} ms units, 1..127: "
                        "use a multiple of 20 ms up to 2540 ms")

    dxl = None
    mit_models: dict[str, MitModel] = {}
    if bus == "dynamixel":
        draw = raw.get("dynamixel", {})
        if not isinstance(draw, dict):
            raise c.err("dynamixel", draw, "expected a table")
        c.unknown(draw, {"return_delay_us", "latency_timer_ms", "read_timeout_ms"}, "dynamixel")
        dxl = DynamixelConfig(
            return_delay_us=c.get(draw, "return_delay_us", "dynamixel", int, 0, nonneg=True),
            latency_timer_ms=c.get(draw, "latency_timer_ms", "dynamixel", float, 1.0, nonneg=True),
            read_timeout_ms=c.get(draw, "read_timeout_ms", "dynamixel", float, 8.0, positive=True),
        )
        if dxl.return_delay_us > 508 or dxl.return_delay_us % 2:
            raise c.err("dynamixel.return_delay_us", dxl.return_delay_us, "must be an even number of µs in 0..508")
        if "mit_models" in raw:
            raise c.err("mit_models", "...", "only CAN rigs (bus = 'can_mit') have MIT model ranges")
    else:
        if "dynamixel" in raw:
            raise c.err("dynamixel", "...", "only Dynamixel rigs have a [dynamixel] table")
        mit_models = _parse_mit_models(c, raw.get("mit_models"))

    limbs: dict[str, LimbConfig] = {}
    lraw = raw.get("limb", [])
    if not isinstance(lraw, list):
        raise c.err("limb", lraw, "expected an array of tables [[limb]]")
    for i, t in enumerate(lraw):
        lc = _parse_limb(c, t, i)
        if lc.name in limbs:
            raise c.err(f"limb[{i}].name", lc.name, "duplicate limb name")
        limbs[lc.name] = lc

    jraw = raw.get("joint")
    if not isinstance(jraw, list) or not jraw:
        raise RigConfigError(f"{path}: no [[joint]] tables: a rig needs at least one joint")
    allowed = {"name", "source", "id", "model", "sign", "offset_deg", "gear", "limits_deg",
               "max_velocity_deg_s", "kp", "kd", "max_torque", "master_id"}
    joints: list[JointConfig] = []
    seen_names: dict[str, int] = {}
    seen_ids: dict[int, str] = {}
    for i, t in enumerate(jraw):
        where = f"joint[{i}]"
        if not isinstance(t, dict):
            raise c.err(where, t, "expected a table")
        c.unknown(t, allowed, where)
        jname = c.get(t, "name", where, str)
        where = f"joint[{i}] '{jname}'"
        if jname in seen_names:
            raise c.err(f"{where}.name", jname, f"duplicate joint name (also joint[{seen_names[jname]}])")
        seen_names[jname] = i
        source = _parse_source(c, t.get("source"), f"{where}.source", limbs)
        mid = c.get(t, "id", where, int)
        model = c.get(t, "model", where, str)
        sign = c.get(t, "sign", where, float, 1.0)
        if sign not in (1.0, -1.0):
            raise c.err(f"{where}.sign", sign, "expected 1 or -1")
        offset = math.radians(c.get(t, "offset_deg", where, float, 0.0))
        gear = c.get(t, "gear", where, float, 1.0, positive=True)
        lim = t.get("limits_deg")
        if not (isinstance(lim, list) and len(lim) == 2 and all(isinstance(x, (int, float)) and not isinstance(x, bool)
                                                                 for x in lim)):
            raise c.err(f"{where}.limits_deg", lim, "expected [lower, upper] in degrees")
        lo, hi = (math.radians(float(x)) for x in lim)
        if not lo < hi:
            raise c.err(f"{where}.limits_deg", lim, "lower must be below upper")
        if not lo <= 0.0 <= hi:
            raise c.err(f"{where}.limits_deg", lim, "must contain 0 (the rig's zero pose)")
        vmax = math.radians(c.get(t, "max_velocity_deg_s", where, float, positive=True))
        if bus == "dynamixel":
            if not 0 <= mid <= 252:
                raise c.err(f"{where}.id", mid, "Dynamixel ids are 0..252")
            if model not in dxt.MODELS:
                raise c.err(f"{where}.model", model, f"unknown Dynamixel model; known: {sorted(dxt.MODELS)}")
            kp = c.get(t, "kp", where, float, 800.0, nonneg=True)
            kd = c.get(t, "kd", where, float, 0.0, nonneg=True)
            for key, v in (("kp", kp), ("kd", kd)):
                if v > dxt.GAIN_MAX or v != int(v):
                    raise c.err(f"{where}.{key}", v, f"Dynamixel position gains are integers 0..{dxt.GAIN_MAX}")
            for key in ("max_torque", "master_id"):
                if key in t:
                    raise c.err(f"{where}.{key}", t[key], "only CAN motors take this field")
            mt, master = 0.0, 0
            jc = JointConfig(jname, source, mid, model, sign, offset, gear, lo, hi, vmax, kp, kd, mt, master)
            for q in (lo, hi):
                ticks = dxt.rad_to_ticks(jc.to_motor(q))
                if not 0 <= ticks <= dxt.TICKS_PER_REV - 1:
                    raise c.err(f"{where}.limits_deg", lim,
                                f"with offset_deg/sign/gear this reaches motor tick {ticks}, outside the single-turn "
                                f"range 0..{dxt.TICKS_PER_REV - 1}")
            mv = dxt.MODELS[model].max_velocity
            if vmax * gear > mv:
                raise c.err(f"{where}.max_velocity_deg_s", math.degrees(vmax),
                            f"the {model} reaches at most {math.degrees(mv / gear):.0f} deg/s at this gear")
        else:
            if not 1 <= mid <= 0x7FE:
                raise c.err(f"{where}.id", mid, "CAN motor ids are 1..0x7FE (standard 11-bit ids)")
            if model not in mit_models:
                raise c.err(f"{where}.model", model, f"no [mit_models.{model}] table; defined: {sorted(mit_models)}")
            m = mit_models[model]
            kp = c.get(t, "kp", where, float, nonneg=True)
            kd = c.get(t, "kd", where, float, nonneg=True)
            mt = c.get(t, "max_torque", where, float, m.t_max, nonneg=True)
            master = c.get(t, "master_id", where, int, mid + 0x10)
            if kp > m.kp_max:
                raise c.err(f"{where}.kp", kp, f"above the {model} kp range 0..{m.kp_max}")
            if kd > m.kd_max:
                raise c.err(f"{where}.kd", kd, f"above the {model} kd range 0..{m.kd_max}")
            if mt > m.t_max:
                raise c.err(f"{where}.max_torque", mt, f"above the {model} torque range ±{m.t_max}")
            if not 1 <= master <= 0x7FE or master == mid:
                raise c.err(f"{where}.master_id", master, "must be a CAN id 1..0x7FE different from the motor id")
            jc = JointConfig(jname, source, mid, model, sign, offset, gear, lo, hi, vmax, kp, kd, mt, master)
            for q in (lo, hi):
                if abs(jc.to_motor(q)) > m.p_max:
                    raise c.err(f"{where}.limits_deg", lim,
                                f"reaches {math.degrees(jc.to_motor(q)):.1f} deg at the motor, outside the {model} "
                                f"position range ±{math.degrees(m.p_max):.1f} deg")
            if vmax * gear > m.v_max:
                raise c.err(f"{where}.max_velocity_deg_s", math.degrees(vmax),
                            f"above the {model} velocity range ±{m.v_max} rad/s at the motor")
        if mid in seen_ids:
            raise c.err(f"{where}.id", mid, f"duplicate motor id (also joint '{seen_ids[mid]}')")
        seen_ids[mid] = jname
        joints.append(jc)

    if bus == "can_mit":
        ids = {j.id for j in joints}
        for j in joints:
            if j.master_id in ids or sum(k.master_id == j.master_id for k in joints) > 1:
                raise c.err(f"joint '{j.name}'.master_id", j.master_id, "collides with another motor or master id")

    cfg = RigConfig(path, name, bus, port, baud, rate_hz, interface, safety, dxl, mit_models, limbs, tuple(joints),
                    rt_prio)
    if bus == "can_mit":
        load = cfg.can_bus_load()
        if load > MAX_CAN_BUS_LOAD:
            max_rate = MAX_CAN_BUS_LOAD * baud / (2 * len(joints) * CAN_FRAME_BITS)
            raise c.err("rig.rate_hz", rate_hz, f"{len(joints)} motors at {rate_hz:g} Hz load the {baud} bit/s bus to "
                                                f"{100 * load:.0f} % (cap {100 * MAX_CAN_BUS_LOAD:.0f} %): "
                                                f"use at most {max_rate:.0f} Hz")
    else:
        cycle = cfg.dynamixel_cycle_s()
        if baud < 1_000_000:
            raise c.err("rig.baud", baud, f"must be >= 1000000: one sync write + sync read of {len(joints)} servos "
                                          f"takes {1e3 * cycle:.0f} ms at {baud} baud and cannot make 30 Hz; set the "
                                          "servos to 1 Mbps (Baud Rate, addr 8 = 3) in Dynamixel Wizard 2.0")
        if cycle > 0.8 / rate_hz:
            raise c.err("rig.rate_hz", rate_hz,
                        f"one sync write + sync read of {len(joints)} servos takes {1e3 * cycle:.1f} ms at {baud} baud; "
                        f"use at most {0.8 / cycle:.0f} Hz or a faster baud rate")
    return cfg


def bundled_rig(name: str) -> Path:
    """Path of an example rig shipped in ``drivers/rigs`` (e.g. ``"upper_body_dynamixel"``)."""
    p = Path(__file__).with_name("rigs") / f"{name}.toml"
    if not p.exists():
        avail = sorted(x.stem for x in p.parent.glob("*.toml"))
        raise RigConfigError(f"{p}: no bundled rig {name!r}; available: {avail}")
    return p


__all__ = [
    "RigConfig", "JointConfig", "SafetyConfig", "DynamixelConfig", "MitModel", "LimbConfig",
    "HingeSource", "RotationSource", "LimbSource", "RigConfigError", "load_rig", "parse_rig", "bundled_rig",
    "CAN_FRAME_BITS", "MAX_CAN_BUS_LOAD",
]
