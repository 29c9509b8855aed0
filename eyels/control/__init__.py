"""Controllers: ``decide(observation, memory) -> (command, memory)``, built by name from config.

``make_controller({"name": "paper", ...})`` returns an object with ``.init_memory(obs)`` and
``.decide(obs, memory)``. Controllers register here by name → ``"module:Class"`` (imported lazily, so a
controller module added later only needs its entry); the class must offer ``from_config(mapping)``.
"""

from __future__ import annotations

import importlib
from collections.abc import Mapping

from eyels.control.base import ControlConfigError, Controller, scale_px
from eyels.control.command import HOLD, Command

#: name → "module:Class". ``servo`` and ``metric`` are written by later issues.
REGISTRY: dict[str, str] = {
    "paper": "eyels.control.paper:PaperController",
    "servo": "eyels.control.servo:ServoController",
    "metric": "eyels.control.metric:MetricController",
}


def available_controllers() -> list[str]:
    """Registered names whose module can be imported now."""
    out = []
    for name, target in REGISTRY.items():
        try:
            importlib.import_module(target.split(":")[0])
        except ModuleNotFoundError:
            continue
        out.append(name)
    return out


def make_controller(cfg: Mapping) -> Controller:
    """Build the controller ``cfg["name"]`` from the rest of ``cfg`` (a dict or DictConfig).

    Unknown names and unknown keys fail with the list of valid ones.
    """
    try:
        d = dict(cfg)
    except (TypeError, ValueError):
        raise ControlConfigError(f"controller config must be a mapping with a 'name', got {cfg!r}") from None
    # ``robust`` (configs/robust/, helper T): the temporal gate / degenerate-light wrapper; popped here so
    # no controller sees it; ``enabled: auto`` is resolved by closed_loop.make_payload (unresolved: off)
    robust = d.pop("robust", None)
    if robust is not None:
        from eyels.control.robust import RobustController, robust_config_from

        enabled, robust_cfg = robust_config_from(robust)
        if enabled is True:
            return RobustController(make_controller(d), robust_cfg)
    name = d.get("name")
    if name not in REGISTRY:
        raise ControlConfigError(f"unknown controller name {name!r}; valid names: {sorted(REGISTRY)}")
    module, cls = REGISTRY[name].split(":")
    try:
        mod = importlib.import_module(module)
    except ModuleNotFoundError as e:
        if e.name != module:
            raise
        raise ControlConfigError(f"controller {name!r} is registered but {module} does not exist yet; "
                                 f"available now: {available_controllers()}") from None
    return getattr(mod, cls).from_config(d)


__all__ = ["Command", "ControlConfigError", "Controller", "HOLD", "REGISTRY", "available_controllers",
           "make_controller", "scale_px"]
