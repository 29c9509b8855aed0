"""What every controller shares: the Controller protocol, pixel-threshold scaling and config checks."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, Protocol

from eyels import geometry as g
from eyels.config_keys import known_fields
from eyels.contracts import Command
from eyels.contracts import Observation


class ControlConfigError(ValueError):
    """A controller config value (or name) out of its allowed range."""


class Controller(Protocol):
    """``decide(observation, memory) -> (command, memory)`` wrapped with its config.

    ``memory`` is a small frozen dataclass; the controller keeps no other state, so a frame can be
    replayed by calling ``decide`` again with the same memory.
    """

    name: str

    def init_memory(self, obs: Observation) -> Any: ...

    def decide(self, obs: Observation, memory: Any) -> tuple[Command, Any]: ...


def scale_px(value_at_1024: float, size: int) -> float:
    """A pixel threshold given at 1024 px (docs/ARCHITECTURE.md, Frames) in pixels of a ``size``-px frame.

    The one place controllers scale their thresholds; it defers to :func:`eyels.geometry.px_scale`.
    """
    return float(value_at_1024) * g.px_scale(int(size))


def config_from_mapping(cls: type, mapping: Mapping | None, group: str = "controller"):
    """Build the dataclass ``cls`` from a mapping, failing with the key's name on unknown keys.

    ``name`` is accepted and dropped (it selects the controller). Values are coerced to the field's
    declared scalar type (int, float, bool, str) so YAML ints work for float fields.
    """
    d = dict(mapping or {})
    d.pop("name", None)
    d, fields = known_fields(cls, d, group, ControlConfigError)
    out = {}
    for k, v in d.items():
        typ = fields[k].type if isinstance(fields[k].type, type) else str(fields[k].type)
        try:
            if typ in (float, "float"):
                v = float(v)
            elif typ in (int, "int"):
                if isinstance(v, bool) or float(v) != int(v):
                    raise ValueError
                v = int(v)
            elif typ in (bool, "bool"):
                if not isinstance(v, bool):
                    raise ValueError
        except (TypeError, ValueError):
            raise ControlConfigError(f"{group}.{k} = {v!r} is not a valid {typ}") from None
        out[k] = v
    cfg = cls(**out)
    if hasattr(cfg, "validate"):
        cfg.validate()
    return cfg


def fast_replace(obj, **changes):
    """``dataclasses.replace`` for frozen dataclasses without ``__post_init__``, ≈ 10× faster.

    Copies the instance dict and overwrites ``changes`` (names must be fields; not re-validated).
    Used on the per-frame hot path (memories, observations, scenes).
    """
    new = object.__new__(type(obj))
    d = new.__dict__
    d.update(obj.__dict__)
    for k, v in changes.items():
        if k not in d:
            raise TypeError(f"{type(obj).__name__} has no field {k!r}")
        d[k] = v
    return new


def check(cond: bool, name: str, value, allowed: str) -> None:
    """Raise :class:`ControlConfigError` naming ``name`` unless ``cond``."""
    if not cond:
        raise ControlConfigError(f"{name} = {value!r} is out of range: {allowed}")
