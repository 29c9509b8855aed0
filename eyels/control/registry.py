"""Controllers built by name from config: ``make_controller({"name": "servo", ...})``.

Every controller is a core (its estimator, law and phases: ``paper``, ``servo``, ``metric``) inside the
:class:`~eyels.control.robust.RobustController`: the shared keypoint gate, holds, light control and safety shield.
``controller.robust`` and ``controller.shield`` hold their settings; ``controller.robust.enabled: false`` runs the core
alone, as published (the paper's reproduction).
"""

from __future__ import annotations

from collections.abc import Mapping

from eyels.config_keys import known_fields
from eyels.control.base import ControlConfigError
from eyels.control.metric import MetricController
from eyels.control.paper import PaperController
from eyels.control.robust import RobustController, robust_config_from
from eyels.control.servo import ServoController
from eyels.control.shield import ShieldConfig

#: name → core class
REGISTRY: dict[str, type] = {"paper": PaperController, "servo": ServoController, "metric": MetricController}


def make_controller(cfg: Mapping) -> RobustController:
    """Build the controller ``cfg["name"]`` from the rest of ``cfg`` (a dict or DictConfig).

    Unknown names and unknown keys fail with the list of valid ones.
    """
    try:
        d = dict(cfg)
    except (TypeError, ValueError):
        raise ControlConfigError(f"controller config must be a mapping with a 'name', got {cfg!r}") from None
    robust = robust_config_from(d.pop("robust", None))
    sd, _ = known_fields(ShieldConfig, d.pop("shield", None), "controller.shield", ControlConfigError)
    try:
        shield = ShieldConfig(**sd)
    except TypeError as e:
        raise ControlConfigError(f"controller.shield: {e}") from None
    name = d.get("name")
    if name not in REGISTRY:
        raise ControlConfigError(f"unknown controller name {name!r}; valid names: {sorted(REGISTRY)}")
    return RobustController(REGISTRY[name].from_config(d), robust, shield)
