"""Wall-clock tests on a shared host.

Tests marked ``realtime`` drive the rig controller and the protocol fakes in real time (a 100-200 Hz
bus loop, watchdogs of a few hundred ms).  On a machine whose CPUs other jobs are using (a shared CI
runner) the loop can be starved for long enough that a timing assertion fails although the code did
what it should.  Such a failure is only re-judged when the kernel says the host was contended while
the test ran: Linux's CPU pressure (``/proc/pressure/cpu``, the share of wall time in which some task
waited for a CPU) above ``CONTENDED`` during the failed run.  Then the test runs again, after waiting
(up to ``QUIET_WAIT_S``) for the pressure to fall, at most ``RUNS`` times in all; each re-run is
reported.  A failure on an uncontended host fails at once, and the last failure stands if every run
was contended.  Hosts without PSI get no re-run.
"""

from __future__ import annotations

import time

import pytest
from _pytest.runner import runtestprotocol

RUNS = 3
CONTENDED = 0.10  # share of wall time with a task waiting for a CPU (unloaded runs here: ~0.01)
QUIET = 0.05
QUIET_WAIT_S = 30.0
PSI = "/proc/pressure/cpu"


def cpu_pressure() -> tuple[float, float] | None:
    """(cumulative "some" stall in s, its 10 s average share) from PSI, or None without PSI."""
    try:
        with open(PSI) as f:
            some = f.readline().split()
        fields = dict(kv.split("=") for kv in some[1:])
        return float(fields["total"]) / 1e6, float(fields["avg10"]) / 100.0
    except (OSError, KeyError, ValueError, IndexError):
        return None


def pytest_configure(config):
    config.addinivalue_line("markers", "realtime: wall-clock test of the control loop; re-run only when "
                                       "the host's CPU pressure says it was contended (tests/conftest.py)")


def _wait_for_quiet() -> None:
    t0 = time.monotonic()
    while time.monotonic() - t0 < QUIET_WAIT_S:
        p = cpu_pressure()
        if p is None or p[1] < QUIET:
            return
        time.sleep(1.0)


def pytest_runtest_protocol(item, nextitem):
    if item.get_closest_marker("realtime") is None or cpu_pressure() is None:
        return None  # pytest's own protocol
    item.ihook.pytest_runtest_logstart(nodeid=item.nodeid, location=item.location)
    for run in range(1, RUNS + 1):
        p0, t0 = cpu_pressure(), time.monotonic()
        reports = runtestprotocol(item, nextitem=nextitem, log=False)
        p1, wall = cpu_pressure(), time.monotonic() - t0
        failed = any(r.failed for r in reports)
        share = (p1[0] - p0[0]) / max(wall, 1e-6) if p0 and p1 else 0.0
        if not failed or share < CONTENDED or run == RUNS:
            break
        item.config.get_terminal_writer().line(
            f"\n{item.nodeid}: failed while the host was contended (CPU pressure {share:.0%} of "
            f"{wall:.1f} s, run {run} of {RUNS}): waiting for a quieter host and running it again")
        _wait_for_quiet()
    for r in reports:
        if failed and run > 1:
            r.sections.append(("re-runs", f"{run} runs, the earlier ones on a contended host"))
        item.ihook.pytest_runtest_logreport(report=r)
    item.ihook.pytest_runtest_logfinish(nodeid=item.nodeid, location=item.location)
    return True
