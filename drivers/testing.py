"""Helpers for tests and benchmarks: bundled rigs with fields overridden, fakes started for them."""

from __future__ import annotations

import copy
import tomllib

from .rig import RigConfig, bundled_rig, parse_rig


def rig_dict(name: str) -> dict:
    """The raw TOML dict of a bundled rig (``drivers/rigs/NAME.toml``)."""
    with open(bundled_rig(name), "rb") as f:
        return tomllib.load(f)


def rig_variant(name: str, *, path: str | None = None, **sections) -> RigConfig:
    """A bundled rig with table fields overridden, e.g. ``rig_variant("legs_can_mit", safety={"ramp_s": 0.5})``."""
    raw = copy.deepcopy(rig_dict(name))
    for section, values in sections.items():
        raw.setdefault(section, {}).update(values)
    return parse_rig(raw, path or f"{name}.toml")
