"""TOML user configs -> typed dataclasses: the one reader every config of the project goes through
(training runs, Kin, the encoder's training, the noise model, the runtime's ``[run]`` table).

- :func:`read_toml` reads a file (or one of its tables) and fails naming the file: missing, not valid
  TOML, table absent or not a table.
- :func:`merge_into` writes a table into a dataclass instance in place, recursing into nested
  dataclasses; unknown keys, a non-table for a nested config, a number where true/false is meant (or
  the reverse), a string for a number, a fraction for an integer and non-finite numbers all fail with
  ``where.key`` and the value.  Integers are accepted for float fields.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from pathlib import Path
from typing import Any


def read_toml(path: str | Path, table: str | None = None, *, what: str = "config",
              error: type[Exception] = ValueError) -> dict[str, Any]:
    """The parsed file ``path`` (or its ``[table]``).  A missing file raises FileNotFoundError (or
    ``error`` when that is not a ValueError), everything else ``error``; messages name the file."""
    path = Path(path)
    missing = FileNotFoundError if issubclass(error, ValueError) else error
    if not path.is_file():
        raise missing(f"{what} not found: {path}")
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise error(f"{path}: not valid TOML: {exc}") from None
    if table is None:
        return data
    sub = data.get(table)
    if not isinstance(sub, dict):
        raise error(f"{path}: missing [{table}] table" if sub is None else f"{path}: [{table}] must be a table")
    return sub


def _check_value(cur: Any, v: Any, where: str) -> Any:
    if isinstance(cur, bool):
        if not isinstance(v, bool):
            raise ValueError(f"{where}: expected true/false, got {v!r}")
        return v
    if isinstance(cur, (int, float)):
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise ValueError(f"{where}: expected a number, got {v!r}")
        if not math.isfinite(v):
            raise ValueError(f"{where}: expected a finite number, got {v!r}")
        if isinstance(cur, int):
            if isinstance(v, float) and not v.is_integer():
                raise ValueError(f"{where}: expected an integer, got {v!r}")
            return int(v)
        return float(v)
    if isinstance(cur, str) and not isinstance(v, str):
        raise ValueError(f"{where}: expected a string, got {v!r}")
    return v


def merge_into(dc: Any, data: dict[str, Any], where: str) -> Any:
    """Write ``data`` into dataclass instance ``dc`` (see the module docstring); returns ``dc``."""
    if not isinstance(data, dict):
        raise ValueError(f"{where}: expected a table, got {type(data).__name__}")
    names = {f.name for f in dataclasses.fields(dc)}
    for k, v in data.items():
        if k not in names:
            raise ValueError(f"{where}: unknown field {k!r} (known: {', '.join(sorted(names))})")
        cur = getattr(dc, k)
        if dataclasses.is_dataclass(cur):
            if not isinstance(v, dict):
                raise ValueError(f"{where}.{k}: expected a table, got {type(v).__name__}")
            merge_into(cur, v, f"{where}.{k}")
        elif cur is None:
            setattr(dc, k, v)
        else:
            setattr(dc, k, _check_value(cur, v, f"{where}.{k}"))
    return dc
