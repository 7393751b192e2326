"""``physhmr rig check|zero|demo`` and the runtime's ``--rig RIG.toml [--fake-hardware]`` helper.

``register(subparsers)`` adds the ``rig`` command to the main CLI; ``python -m
physhmr.drivers.cli rig ...`` works on its own too.  Exit codes: 0 ok, 1 check failed /
fault, 2 bad rig file or refused.
"""

from __future__ import annotations

import argparse
import logging
import math
import sys
import time
from pathlib import Path

from .base import DriverError
from .controller import RigController, estop_key_thread, install_estop_signal, make_driver, start_fakes
from .rig import MAX_CAN_BUS_LOAD, RigConfig, RigConfigError, load_rig

log = logging.getLogger("physhmr.drivers.cli")


def _print(*a):
    print(*a, flush=True)


def _latency_timer(port: str) -> int | None:
    name = Path(port).resolve().name
    p = Path(f"/sys/bus/usb-serial/devices/{name}/latency_timer")
    try:
        return int(p.read_text().strip())
    except (OSError, ValueError):
        return None


def _joint_table(rig: RigConfig) -> None:
    _print(f"{'joint':<18} {'id':>5} {'model':<11} {'source':<44} {'limits (deg)':>15} {'vmax':>6}")
    for j in rig.joints:
        src = j.source
        s = getattr(src, "hinge", None) or (f"{src.body} rel {src.relative_to} {src.order}.{src.axis}"
                                            if hasattr(src, "order") else f"{src.limb}.{src.dof}")
        _print(f"{j.name:<18} {j.id:>5} {j.model:<11} {s:<44} {math.degrees(j.lower):>7.1f}..{math.degrees(j.upper):<6.1f}"
               f" {math.degrees(j.max_velocity):>6.0f}")


def check_rig(rig: RigConfig, *, fake: bool = False, fix: bool = False, reboot: bool = False,
              fake_kwargs: dict | None = None) -> int:
    """Validate timing and settings, talk to every motor; prints a report, returns an exit code."""
    from . import dynamixel_tables as dxt
    problems: list[str] = []
    _print(f"rig {rig.name!r} ({rig.path}): {rig.bus}, {len(rig.joints)} joints, port {rig.port}, {rig.baud} "
           f"{'baud' if rig.bus == 'dynamixel' else 'bit/s'}, driver loop {rig.rate_hz:g} Hz")
    _joint_table(rig)
    fk = None
    if fake:
        if rig.bus == "dynamixel":
            from .fake_dynamixel import FakeDynamixelBus
            kw = dict(baud=rig.baud, return_delay=rig.dynamixel.return_delay_us // 2)
            kw.update(fake_kwargs or {})
            fk = FakeDynamixelBus({j.id: j.model for j in rig.joints}, **kw).start()
            rig = rig.with_port(fk.port)
        else:
            rig, fk = start_fakes(rig)
        _print(f"(fake hardware on {rig.port})")
    try:
        if rig.bus == "dynamixel":
            cyc = rig.dynamixel_cycle_s()
            fac = rig.dynamixel_cycle_s(dxt.FACTORY_BAUD, dxt.FACTORY_RETURN_DELAY * dxt.RETURN_DELAY_UNIT_US)
            _print(f"wire time per cycle (sync write + sync read of {len(rig.joints)}): {1e3 * cyc:.2f} ms at "
                   f"{rig.baud} baud; {1e3 * fac:.1f} ms at the factory 57600 baud / 500 µs return delay")
            if rig.baud < 1_000_000:
                problems.append(f"rig.baud = {rig.baud}: must be >= 1000000 (at 57600 a {len(rig.joints)}-servo "
                                f"cycle takes {1e3 * fac:.0f} ms and cannot make 30 Hz)")
            if rig.dynamixel.return_delay_us != 0:
                problems.append(f"dynamixel.return_delay_us = {rig.dynamixel.return_delay_us}: must be 0")
            lt = _latency_timer(rig.port)
            if lt is not None and lt > 1:
                problems.append(f"USB latency timer of {rig.port} is {lt} ms: run "
                                f"`echo 1 | sudo tee /sys/bus/usb-serial/devices/{Path(rig.port).resolve().name}"
                                f"/latency_timer` (or a udev rule, see docs/hardware.md)")
            drv = make_driver(rig)
            try:
                drv.connect()
            except DriverError as e:
                problems.append(str(e))
                problems.append("new servos answer at the factory 57600 baud: in Dynamixel Wizard 2.0 set Baud Rate "
                                "(addr 8) = 3 (1 Mbps) and Return Delay Time (addr 9) = 0 on every servo, one at a time")
                drv = None
            if drv is not None:
                settings = drv.settings()
                want_baud = dxt.BAUD_INDEX[rig.baud]
                for j in rig.joints:
                    s = settings[j.id]
                    baud = dxt.BAUD_FROM_INDEX.get(s["baud_rate"], s["baud_rate"])
                    rd = s["return_delay_time"] * dxt.RETURN_DELAY_UNIT_US
                    flag = []
                    if s["baud_rate"] != want_baud or baud < 1_000_000:
                        flag.append(f"baud register {s['baud_rate']} ({baud}) -> set addr 8 = {want_baud}")
                    if rd != 0:
                        flag.append(f"return delay {rd} µs -> set addr 9 = 0")
                        if fix:
                            drv.write(j.id, "torque_enable", 0)
                            drv.write(j.id, "return_delay_time", 0)
                            flag[-1] += " (fixed)"
                    if s["hardware_error_status"]:
                        flag.append(f"hardware error: {dxt.hw_error_text(s['hardware_error_status'])} -> fix the cause, "
                                    "then power-cycle or reboot the servo (--reboot)")
                        if reboot:
                            drv.reboot(j.id)
                            flag[-1] += " (rebooted)"
                    _print(f"  id {j.id:>3} {j.name:<18} ok model, baud {baud}, return delay {rd} µs, op mode "
                           f"{s['operating_mode']}" + ("" if not flag else "  !! " + "; ".join(flag)))
                    problems += [f"id {j.id} ('{j.name}'): {f}" for f in flag if not f.endswith(("(fixed)", "(rebooted)"))]
                drv.close()
        else:
            load = rig.can_bus_load()
            _print(f"bus load at {rig.rate_hz:g} Hz: {100 * load:.1f} % of {rig.baud} bit/s "
                   f"(cap {100 * MAX_CAN_BUS_LOAD:.0f} %)")
            drv = make_driver(rig)
            try:
                drv.connect()
                for i, j in enumerate(rig.joints):
                    err = drv.fb.error_text[i]
                    _print(f"  id 0x{j.id:02X} {j.name:<18} feedback id 0x{j.master_id:02X}, position "
                           f"{math.degrees(drv.fb.position[i]):7.2f} deg" + (f"  !! {err}" if err else ""))
                    if err:
                        problems.append(f"'{j.name}': {err}")
                _print(f"  reminder: set each motor's CAN timeout register to {rig.safety.motor_watchdog_ms:g} ms "
                       "(Damiao: TIMEOUT, in the vendor tool) so the motors disable themselves if the host stops")
            except DriverError as e:
                problems.append(str(e))
            finally:
                drv.close()
    finally:
        if fk is not None:
            fk.stop()
    if problems:
        _print("FAIL:")
        for p in problems:
            _print(f"  - {p}")
        return 1
    _print("OK")
    return 0


def zero_rig(rig: RigConfig, *, yes: bool, fake: bool = False) -> int:
    """Make the rig's current pose its zero (Dynamixel Homing Offset / MIT set-zero frame)."""
    from . import dynamixel_tables as dxt
    if not yes:
        _print("rig zero writes the current pose as every joint's zero into the motors. Put the rig in its zero pose "
               "(arms hanging, legs straight), then run again with --yes.")
        return 2
    fk = None
    if fake:
        rig, fk = start_fakes(rig)
    drv = make_driver(rig)
    try:
        drv.connect()
        if rig.bus == "dynamixel":
            for j in rig.joints:
                drv.write(j.id, "torque_enable", 0)
                present = drv.read_reg(j.id, "present_position")
                homing = drv.read_reg(j.id, "homing_offset")
                want = dxt.rad_to_ticks(j.offset)
                drv.write(j.id, "homing_offset", homing + want - present)
                _print(f"  id {j.id:>3} {j.name:<18} homing offset {homing} -> {homing + want - present}")
        else:
            replied = drv.set_zero()
            missing = [j.name for i, j in enumerate(rig.joints) if i not in replied]
            if missing:
                raise DriverError(f"no reply to set-zero from {missing}", tuple(missing))
            for i, j in enumerate(rig.joints):
                _print(f"  id 0x{j.id:02X} {j.name:<18} zeroed (reads {math.degrees(drv.fb.position[i]):.2f} deg)")
        _print("OK: the current pose is now the rig's zero")
        return 0
    except DriverError as e:
        _print(f"FAIL: {e}")
        return 1
    finally:
        drv.close()
        if fk is not None:
            fk.stop()


def demo_rig(path: str, *, fake: bool, seconds: float, freq_hz: float = 0.3) -> int:
    """Drive the rig from the procedural humanoid motion (bring-up / soak), e-stop on USR1 or a key."""
    from .synthetic import SyntheticMotion
    rig = RigController.from_file(path, fake=fake)
    install_estop_signal(rig)
    estop_key_thread(rig)
    motion = SyntheticMotion(freq_hz=freq_hz)
    try:
        rig.update(motion.frame(0.0))
        st = rig.start()
        _print(st.summary())
        if not st.ok:
            for f in st.faults:
                _print(f"  fault {f.kind.value}: {f.message}")
            return 1
        t0 = time.monotonic()
        k = 0
        while time.monotonic() - t0 < seconds:
            t = k / 30.0
            rig.update(motion.frame(t))
            k += 1
            time.sleep(max(0.0, t0 + k / 30.0 - time.monotonic()))
            if k % 30 == 0:
                _print(rig.status().summary())
        st = rig.status()
        if not st.ok:
            _print(st.summary())
            for f in st.faults:
                _print(f"  fault {f.kind.value}: {f.message}")
        return 0 if st.ok else 1
    finally:
        rig.close()


# --- the runtime's helper ---------------------------------------------------------------------

def add_rig_arguments(parser: argparse.ArgumentParser) -> None:
    """``--rig RIG.toml [--fake-hardware]`` for ``physhmr run``."""
    parser.add_argument("--rig", type=str, default=None, help="drive a servo rig (TOML, see drivers/rigs/)")
    parser.add_argument("--fake-hardware", action="store_true",
                        help="run the rig against protocol-level fake motors in-process")


def open_rig_from_args(args, *, start: bool = False) -> RigController | None:
    """The rig named by ``--rig`` (None without it), connected, torque still off.

    Call ``rig.start()`` when the loop is about to send frames (the command watchdog starts
    then), or pass ``start=True``.  Bad rig files exit with 2; bus problems are printed and left
    in ``rig.status()`` (the run goes on without moving the rig).  E-stop on SIGUSR1.
    """
    if getattr(args, "rig", None) is None:
        return None
    try:
        rig = RigController.from_file(args.rig, fake=getattr(args, "fake_hardware", False))
    except RigConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        raise SystemExit(2)
    install_estop_signal(rig)
    st = rig.start() if start else rig.connect()
    for f in st.faults:
        print(f"rig fault {f.kind.value}: {f.message}", file=sys.stderr)
    return rig


# --- argparse -----------------------------------------------------------------------------------

def register(subparsers) -> None:
    p = subparsers.add_parser("rig", help="servo rigs: check, zero, demo")
    sub = p.add_subparsers(dest="rig_command", required=True)
    c = sub.add_parser("check", help="validate a rig file, timing and motor settings")
    c.add_argument("rig")
    c.add_argument("--fake-hardware", action="store_true")
    c.add_argument("--fix", action="store_true", help="write Return Delay Time 0 where it is not")
    c.add_argument("--reboot", action="store_true", help="reboot servos that report a hardware error")
    c.set_defaults(func=_cmd_check)
    z = sub.add_parser("zero", help="make the current pose the rig's zero")
    z.add_argument("rig")
    z.add_argument("--yes", action="store_true")
    z.add_argument("--fake-hardware", action="store_true")
    z.set_defaults(func=_cmd_zero)
    d = sub.add_parser("demo", help="drive the rig from a procedural motion (bring-up)")
    d.add_argument("rig")
    d.add_argument("--fake-hardware", action="store_true")
    d.add_argument("--seconds", type=float, default=10.0)
    d.add_argument("--freq", type=float, default=0.3)
    d.set_defaults(func=_cmd_demo)


def _load(path: str) -> RigConfig:
    try:
        return load_rig(path)
    except RigConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        raise SystemExit(2)


def _cmd_check(args) -> int:
    return check_rig(_load(args.rig), fake=args.fake_hardware, fix=args.fix, reboot=args.reboot)


def _cmd_zero(args) -> int:
    return zero_rig(_load(args.rig), yes=args.yes, fake=args.fake_hardware)


def _cmd_demo(args) -> int:
    _load(args.rig)
    return demo_rig(args.rig, fake=args.fake_hardware, seconds=args.seconds, freq_hz=args.freq)


def main(argv=None) -> int:
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    parser = argparse.ArgumentParser(prog="physhmr")
    register(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(argv)
    return int(args.func(args) or 0)


if __name__ == "__main__":
    raise SystemExit(main())
