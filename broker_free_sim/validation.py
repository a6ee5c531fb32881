"""Checked access to scenario tables: every field read is typed and range-checked, and
unknown keys are errors. A bad field raises ScenarioError naming it (exit status 2)."""

from __future__ import annotations

import math

import numpy as np


class ScenarioError(ValueError):
    """A scenario field (file or flag) has a wrong type or value."""

    def __init__(self, field_name: str, value, allowed: str):
        self.field = field_name
        super().__init__(f"scenario field '{field_name}': got {value!r}, expected {allowed}")


class Table:
    """Typed access to one TOML table; remembers what was read to reject unknown keys."""

    def __init__(self, raw, path: str):
        if not isinstance(raw, dict):
            raise ScenarioError(path or "scenario", raw, "a table")
        self.raw, self.path, self.seen = raw, path, set()

    def name(self, key):
        return f"{self.path}.{key}" if self.path else key

    def get(self, key, default):
        self.seen.add(key)
        return self.raw.get(key, default)

    def table(self, key) -> "Table":
        return Table(self.get(key, {}), self.name(key))

    def number(self, key, default, lo=-math.inf, hi=math.inf, lo_open=False, integer=False, hi_open=False,
               why=""):
        """A number in [lo, hi] (open at lo or hi as asked); `why` follows the range in the error."""
        v = self.get(key, default)
        expected = ("an integer" if integer else "a number") + _range_text(lo, hi, lo_open, hi_open) + why
        ok_type = isinstance(v, int) if integer else isinstance(v, (int, float))
        if isinstance(v, bool) or not ok_type or (not integer and not math.isfinite(v)):
            raise ScenarioError(self.name(key), v, expected)
        if v < lo or v > hi or (lo_open and v == lo) or (hi_open and v == hi):
            raise ScenarioError(self.name(key), v, expected)
        return v if integer else float(v)

    def flag(self, key, default):
        v = self.get(key, default)
        if not isinstance(v, bool):
            raise ScenarioError(self.name(key), v, "true or false")
        return v

    def choice(self, key, default, allowed):
        v = self.get(key, default)
        if v not in allowed:
            raise ScenarioError(self.name(key), v, "one of " + ", ".join(map(repr, allowed)))
        return v

    def string(self, key, default):
        v = self.get(key, default)
        if not isinstance(v, str):
            raise ScenarioError(self.name(key), v, "a string")
        return v

    def vector(self, key, default, length, lo=-math.inf, lo_open=False):
        v = self.get(key, default)
        if (not isinstance(v, (list, tuple)) or len(v) != length
                or not all(finite(x) and (x > lo or (x == lo and not lo_open)) for x in v)):
            bound = "" if lo == -math.inf else f" each {'>' if lo_open else '>='} {lo}"
            raise ScenarioError(self.name(key), v, f"a list of {length} finite numbers{bound}")
        return tuple(float(x) for x in v)

    def matrix(self, key, rows, cols):
        v = self.get(key, None)
        if (not isinstance(v, list) or len(v) != rows
                or not all(isinstance(r, list) and len(r) == cols and all(map(finite, r)) for r in v)):
            raise ScenarioError(self.name(key), v, f"a list of {rows} lists of {cols} finite numbers")
        return np.asarray(v, dtype=float)

    def close(self):
        unknown = sorted(set(self.raw) - self.seen)
        if unknown:
            raise ScenarioError(self.name(unknown[0]), self.raw[unknown[0]],
                                "no such key here; known keys: " + ", ".join(sorted(self.seen)))


def finite(x):
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def _range_text(lo, hi, lo_open, hi_open=False):
    parts = []
    if lo != -math.inf:
        parts.append(f"{'>' if lo_open else '>='} {lo:g}")
    if hi != math.inf:
        parts.append(f"{'<' if hi_open else '<='} {hi:g}")
    return (" " + " and ".join(parts)) if parts else ""


