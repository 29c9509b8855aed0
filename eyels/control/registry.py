"""Controllers built by name from config: ``make_controller({"name": "servo", ...})``.

Every controller offers ``init_memory(obs)`` and ``decide(obs, memory) -> (command, memory)``; its class offers
``from_config(mapping)``. ``controller.robust`` (configs/robust/) wraps it in the robust controller.
"""

from __future__ import annotations

from collections.abc import Mapping

from eyels.control.base import ControlConfigError, Controller
from eyels.control.metric import MetricController
from eyels.control.paper import PaperController
from eyels.control.robust import RobustController, robust_config_from
from eyels.control.servo import ServoController

#: name → controller class
REGISTRY: dict[str, type] = {"paper": PaperController, "servo": ServoController, "metric": MetricController}


def make_controller(cfg: Mapping) -> Controller:
    """Build the controller ``cfg["name"]`` from the rest of ``cfg`` (a dict or DictConfig).

    Unknown names and unknown keys fail with the list of valid ones.
    """
    try:
        d = dict(cfg)
    except (TypeError, ValueError):
        raise ControlConfigError(f"controller config must be a mapping with a 'name', got {cfg!r}") from None
    # ``robust``: popped here so no controller sees it; ``enabled: auto`` is resolved by the runner (unresolved: off)
    robust = d.pop("robust", None)
    if robust is not None:
        enabled, robust_cfg = robust_config_from(robust)
        if enabled is True:
            return RobustController(make_controller(d), robust_cfg)
    name = d.get("name")
    if name not in REGISTRY:
        raise ControlConfigError(f"unknown controller name {name!r}; valid names: {sorted(REGISTRY)}")
    return REGISTRY[name].from_config(d)
