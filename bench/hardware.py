"""Command-cycle latency of the two bundled rigs against the protocol-level fakes.

    python bench/hardware.py [--cycles 2000] [--write-docs]

Measures, per rig:

* driver cycle: one ``command()`` + ``read()`` through the real driver (Dynamixel: a GroupSyncWrite
  of 10 goal positions + a Sync Read of 10 servos over the pty, the fake charging the wire time at
  1 Mbps; CAN: 12 MIT frames out + 12 replies on python-can's virtual bus, which has no wire time:
  the 1 Mbit/s wire time is computed beside it);
* controller cycle: the RigController thread's whole cycle (safety step + command + read) while a
  30 Hz synthetic humanoid drives it, and the tracking RMS the fakes logged after the ramp.

``--write-docs`` replaces the table between the markers in docs/hardware.md.
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

from physhmr.drivers import controller as ctl
from physhmr.drivers import dynamixel_tables as dxt
from physhmr.drivers.base import Mode, MotorCommand
from physhmr.drivers.rig import CAN_FRAME_BITS, bundled_rig, load_rig
from physhmr.drivers.synthetic import SyntheticMotion

DOCS = Path(__file__).resolve().parents[1] / "docs" / "hardware.md"
START, END = "<!-- bench:hardware:start -->", "<!-- bench:hardware:end -->"


def driver_cycles(name: str, cycles: int) -> tuple[np.ndarray, float]:
    rig = load_rig(bundled_rig(name))
    rig, fake = ctl.start_fakes(rig)
    drv = ctl.make_driver(rig)
    try:
        drv.connect()
        drv.enable()
        n = len(rig.joints)
        cmd = MotorCommand(Mode.POSITION, np.zeros(n), np.zeros(n), np.array([j.kp for j in rig.joints]),
                           np.array([j.kd for j in rig.joints]), np.zeros(n))
        lat = np.empty(cycles)
        period = 1.0 / rig.rate_hz
        for k in range(cycles):
            cmd.position[:] = 0.2 * math.sin(2 * math.pi * 0.5 * k * period)
            t0 = time.perf_counter()
            drv.command(cmd)
            drv.read()
            lat[k] = time.perf_counter() - t0
            time.sleep(max(0.0, period - lat[k]))
        wire = rig.dynamixel_cycle_s() if rig.bus == "dynamixel" else 2 * n * CAN_FRAME_BITS / rig.baud
        return lat, wire
    finally:
        drv.close()
        fake.stop()


def controller_run(name: str, seconds: float) -> tuple[np.ndarray, float, str]:
    from physhmr.drivers.testing import rig_variant
    rig = rig_variant(name, safety={"ramp_s": 0.5})
    rig, fake = ctl.start_fakes(rig)
    rc = ctl.RigController(rig, fake=fake)
    motion = SyntheticMotion(freq_hz=0.2)
    hist = []
    try:
        rc.update(motion.frame(0.0))
        rc.start()
        t0 = time.monotonic()
        k = 0
        while time.monotonic() - t0 < seconds:
            hist.append((time.monotonic(), rc.update(motion.frame(k / 30.0))))
            k += 1
            time.sleep(max(0.0, t0 + k / 30.0 - time.monotonic()))
        lat = rc._lat[:min(rc._cycles, len(rc._lat))].copy()
        T = np.array([h[0] for h in hist])
        Q = np.array([h[1] for h in hist])
        errs = []
        for i, j in enumerate(rig.joints):
            if rig.bus == "dynamixel":
                log = list(fake.servos[j.id].goal_log)
                t = np.array([g.t for g in log])
                pos = np.array([j.from_motor(dxt.ticks_to_rad(g.position)) for g in log])
            else:
                log = list(fake.motors[j.id].log)
                t = np.array([g.t for g in log])
                pos = np.array([j.from_motor(g.position) for g in log])
            sel = (t > T[0] + 0.8) & (t < T[-1])
            errs.append(pos[sel] - np.interp(t[sel], T, Q[:, i]))
        rms = max(math.degrees(math.sqrt(np.mean(e ** 2))) for e in errs)
        faults = sorted({f.kind.value for f in rc.status().faults})
        return lat, rms, ", ".join(faults) if faults else "none"
    finally:
        rc.close()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cycles", type=int, default=2000)
    ap.add_argument("--seconds", type=float, default=8.0)
    ap.add_argument("--write-docs", action="store_true")
    args = ap.parse_args(argv)
    rows = []
    for name, label in (("upper_body_dynamixel", "10 Dynamixel XM430/XL430, 1 Mbps, 100 Hz loop"),
                        ("legs_can_mit", "12 CAN MIT motors, 1 Mbit/s, 200 Hz loop")):
        lat, wire = driver_cycles(name, args.cycles)
        clat, rms, faults = controller_run(name, args.seconds)
        p = lambda a, q: 1e3 * float(np.percentile(a, q))  # noqa: E731
        rows.append(f"| {label} | {p(lat, 50):.2f} | {p(lat, 99):.2f} | {1e3 * wire:.2f} | {p(clat, 50):.2f} | "
                    f"{p(clat, 99):.2f} | {rms:.2f} | {faults} |")
        print(rows[-1], flush=True)
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    table = "\n".join([
        START,
        f"Measured by `python bench/hardware.py` on {os.cpu_count()} cores ({platform.machine()}, Python "
        f"{platform.python_version()}, load average {load:.1f} while measuring), against the protocol-level fakes; "
        f"{args.cycles} driver cycles, {args.seconds:g} s of 30 Hz synthetic motion (0.2 Hz).",
        "",
        "| rig | driver cycle p50 (ms) | p99 (ms) | wire time (ms) | controller cycle p50 (ms) | p99 (ms) | "
        "tracking RMS, worst joint (deg) | faults during the run |",
        "|---|---|---|---|---|---|---|---|",
        *rows,
        "",
        "Wire time: Dynamixel = sync write + sync read bytes at 1 Mbps with return delay 0 (the fake charges it); "
        "CAN = 24 frames x 138 bits (worst-case stuffing) at 1 Mbit/s, computed (python-can's virtual bus "
        "delivers at once, so the CAN driver figures are host overhead only).",
        END,
    ])
    print(table)
    if args.write_docs:
        text = DOCS.read_text()
        if START not in text or END not in text:
            print(f"{DOCS}: markers {START} / {END} missing", file=sys.stderr)
            return 1
        a, b = text.index(START), text.index(END) + len(END)
        DOCS.write_text(text[:a] + table + text[b:])
        print(f"wrote {DOCS}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
