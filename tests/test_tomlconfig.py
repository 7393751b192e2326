"""The one TOML -> dataclass reader (sim.tomlconfig) every user config goes through."""

from __future__ import annotations

from dataclasses import dataclass, field

import pytest

from physhmr.sim.tomlconfig import merge_into, read_toml


@dataclass
class Inner:
    rate: float = 1.0
    count: int = 2


@dataclass
class Outer:
    name: str = "a"
    on: bool = False
    sizes: list = field(default_factory=lambda: [1, 2])
    inner: Inner = field(default_factory=Inner)
    path: str | None = None


def test_merge_into_types_and_nesting():
    c = merge_into(Outer(), {"name": "b", "on": True, "sizes": [3], "inner": {"rate": 2, "count": 5.0},
                             "path": "x"}, "cfg")
    assert (c.name, c.on, c.sizes, c.inner.rate, c.inner.count, c.path) == ("b", True, [3], 2.0, 5, "x")
    assert isinstance(c.inner.rate, float) and isinstance(c.inner.count, int)


@pytest.mark.parametrize("data, msg", [
    ({"nme": "b"}, r"cfg: unknown field 'nme' \(known: inner, name, on, path, sizes\)"),
    ({"on": 1}, r"cfg.on: expected true/false, got 1"),
    ({"inner": {"rate": "fast"}}, r"cfg.inner.rate: expected a number, got 'fast'"),
    ({"inner": {"rate": True}}, r"cfg.inner.rate: expected a number, got True"),
    ({"inner": {"rate": float("nan")}}, r"cfg.inner.rate: expected a finite number"),
    ({"inner": {"count": 2.5}}, r"cfg.inner.count: expected an integer, got 2.5"),
    ({"inner": 3}, r"cfg.inner: expected a table, got int"),
    ({"name": 4}, r"cfg.name: expected a string, got 4"),
])
def test_merge_into_refuses_naming_the_field(data, msg):
    c = Outer()
    with pytest.raises(ValueError, match=msg):
        merge_into(c, data, "cfg")


def test_read_toml_names_the_file(tmp_path):
    p = tmp_path / "c.toml"
    p.write_text('[kin]\nrate = 3\n[flat]\n')
    assert read_toml(p, "kin") == {"rate": 3}
    assert set(read_toml(p)) == {"kin", "flat"}
    with pytest.raises(ValueError, match=r"c.toml: missing \[other\] table"):
        read_toml(p, "other")
    with pytest.raises(FileNotFoundError, match="kin config not found: .*none.toml"):
        read_toml(tmp_path / "none.toml", what="kin config")
    (tmp_path / "bad.toml").write_text("[kin\n")
    with pytest.raises(ValueError, match="bad.toml: not valid TOML"):
        read_toml(tmp_path / "bad.toml", "kin")

    class MyError(RuntimeError):
        pass

    with pytest.raises(MyError, match="not found"):
        read_toml(tmp_path / "none.toml", error=MyError)
