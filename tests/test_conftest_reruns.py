"""tests/conftest.py re-judges a failed ``realtime`` test only when the host was contended.

An inner pytest session runs with a copy of that conftest whose PSI file is one the inner tests
write themselves: contention is simulated by advancing its "some" total while a test runs.
"""

import subprocess
import sys
from pathlib import Path

import pytest

PSI_LINE = "some avg10=0.00 avg60=0.00 avg300=0.00 total={}\nfull avg10=0.00 avg60=0.00 avg300=0.00 total=0\n"

INNER = '''
import pytest
from pathlib import Path

HERE = Path(__file__).parent
PSI = HERE / "psi"


def runs(name):
    f = HERE / name
    n = int(f.read_text()) + 1 if f.exists() else 1
    f.write_text(str(n))
    return n


def contend(seconds):
    total = int(PSI.read_text().split("total=")[1].split()[0])
    PSI.write_text(PSI_LINE.format(total + int(seconds * 1e6)))


@pytest.mark.realtime
def test_fails_once_under_contention():
    if runs("a") == 1:
        contend(60.0)  # a minute of CPU stall inside a sub-second test: contended
        assert False, "starved"


@pytest.mark.realtime
def test_fails_on_a_quiet_host():
    runs("b")
    assert False, "a real failure"


@pytest.mark.realtime
def test_always_contended():
    runs("c")
    contend(60.0)
    assert False, "starved every time"


def test_unmarked_is_never_rerun():
    runs("d")
    contend(60.0)
    assert False
'''


@pytest.fixture
def inner(tmp_path):
    conftest = (Path(__file__).parent / "conftest.py").read_text()
    assert 'PSI = "/proc/pressure/cpu"' in conftest
    (tmp_path / "conftest.py").write_text(conftest.replace('PSI = "/proc/pressure/cpu"',
                                                           f'PSI = "{tmp_path / "psi"}"'))
    (tmp_path / "psi").write_text(PSI_LINE.format(0))
    (tmp_path / "test_inner.py").write_text(f"PSI_LINE = {PSI_LINE!r}\n" + INNER)
    return tmp_path


def _run(d):
    return subprocess.run([sys.executable, "-m", "pytest", "-p", "no:cacheprovider", "-rA", "-q", "test_inner.py"],
                          cwd=d, capture_output=True, text=True, timeout=120)


def test_reruns_only_contended_failures(inner):
    res = _run(inner)
    out = res.stdout
    assert res.returncode == 1, out
    n = {k: int((inner / k).read_text()) for k in "abcd"}
    # contended once, then passed; a quiet failure runs once; always contended: every run, then it fails;
    # a test without the marker: once
    assert n == {"a": 2, "b": 1, "c": 3, "d": 1}, (n, out)
    assert "PASSED test_inner.py::test_fails_once_under_contention" in out
    for t in ("test_fails_on_a_quiet_host", "test_always_contended", "test_unmarked_is_never_rerun"):
        assert f"FAILED test_inner.py::{t}" in out
    assert "3 failed, 1 passed" in out
    assert out.count("failed while the host was contended") == 3  # a's one re-run and c's two
    assert "run 1 of 3" in out and "run 2 of 3" in out


def test_no_psi_no_rerun(inner):
    (inner / "psi").unlink()
    res = _run(inner)
    n = {k: int((inner / k).read_text()) for k in "abcd"}
    assert n == {"a": 1, "b": 1, "c": 1, "d": 1}, res.stdout
    assert "failed while the host was contended" not in res.stdout
