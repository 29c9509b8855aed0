"""The checks every config shares: unknown keys fail by name, and every numeric value is finite and in its range.

A dataclass field declared with :func:`num` carries its allowed range; :func:`check_ranges` checks every such field
of a config (NaN and ±inf fail, a float where an integer belongs fails), naming the key and the range, before any
work starts.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping


def num(default, lo: float, hi: float, unit: str = "", integer: bool = False):
    """A numeric dataclass field with its allowed range [lo, hi] (and unit, for the message)."""
    return dataclasses.field(default=default, metadata={"range": (lo, hi), "unit": unit, "integer": integer})


def check_ranges(cfg, prefix: str, error: type[Exception]) -> None:
    """Raise ``error`` naming the first field of ``cfg`` declared with :func:`num` whose value is not a finite number
    in its range (``prefix``: the config's path, e.g. ``controller``)."""
    for f in dataclasses.fields(cfg):
        meta = f.metadata.get("range")
        if meta is None:
            continue
        v = getattr(cfg, f.name)
        lo, hi = meta
        unit = f.metadata.get("unit", "")
        what = (f"an integer in [{int(lo)}, {int(hi)}]" if f.metadata.get("integer")
                else f"a number in [{lo:g}, {hi:g}]")
        what += f" {unit}" if unit else ""
        ok = isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and lo <= v <= hi
        if ok and f.metadata.get("integer"):
            ok = float(v) == int(v)
        if not ok:
            raise error(f"{prefix}.{f.name} = {v!r} is out of range: {what}")


def known_fields(cls: type, mapping: Mapping | None, group: str, error: type[Exception]) -> tuple[dict, dict]:
    """(``dict(mapping)``, {field name: Field} of dataclass ``cls``); raise ``error`` naming unknown keys."""
    d = dict(mapping or {})
    known = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(d) - set(known))
    if unknown:
        raise error(f"unknown {group} config key(s) {unknown}; allowed: {sorted(known)}")
    return d, known
