"""The one check every config builder shares: unknown keys fail by name, listing the allowed ones."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping


def known_fields(cls: type, mapping: Mapping | None, group: str, error: type[Exception]) -> tuple[dict, dict]:
    """(``dict(mapping)``, {field name: Field} of dataclass ``cls``); raise ``error`` naming unknown keys."""
    d = dict(mapping or {})
    known = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(d) - set(known))
    if unknown:
        raise error(f"unknown {group} config key(s) {unknown}; allowed: {sorted(known)}")
    return d, known
