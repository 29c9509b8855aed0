"""One source of defaults: the config dataclasses, registered as Hydra structured configs.

:func:`register` stores, in Hydra's ConfigStore, a node per config-group option built from the (frozen) dataclass
that holds its defaults: ``scene/default`` (:class:`~eyels.scene.SceneConfig`), ``render/default``, ``robot/default``,
``disturb/default`` (:class:`~eyels.sim.disturb.DisturbConfig`), ``eval/default`` (:class:`~eyels.runner.EvalConfig`),
``controller/{paper,servo,metric}`` (each core's config with ``robust`` and ``shield``), ``perception/{oracle,learned}`` (each perception's config with the episode's task keys and
the noise keys). YAML files in ``configs/`` hold overrides only (``eval/benchmark.yaml``, ``experiment/*.yaml``, ...):
a key a dataclass does not have fails at composition, a value of the wrong type fails by its key.
"""

from __future__ import annotations

import dataclasses
import typing
from dataclasses import MISSING, field, fields, is_dataclass

from hydra.core.config_store import ConfigStore

from eyels.control.metric import MetricConfig
from eyels.control.paper import PaperConfig
from eyels.control.robust import RobustConfig
from eyels.control.servo import ServoConfig
from eyels.control.shield import ShieldConfig
from eyels.perception.learned import LearnedConfig
from eyels.perception.noisy import NoiseConfig
from eyels.render import RenderConfig
from eyels.runner import EvalConfig, TaskConfig
from eyels.scene import SceneConfig
from eyels.sim.oracle import OracleConfig
from eyels.sim.disturb import DisturbConfig
from eyels.sim.robot import RobotConfig

_NODES: dict[type, type] = {}


def _dataclass_of(t) -> type | None:
    """The dataclass a field's type names (through ``X | None``), or None."""
    if is_dataclass(t):
        return t
    for a in typing.get_args(t):
        if is_dataclass(a):
            return a
    return None


def node(cls: type, name: str | None = None, extra: tuple = ()) -> type:
    """A mutable mirror of dataclass ``cls`` (its fields, types and defaults; nested dataclasses mirrored too) for
    Hydra's ConfigStore, plus ``extra`` fields (name, type, field)."""
    if cls in _NODES and not extra:
        return _NODES[cls]
    hints = typing.get_type_hints(cls)
    out = []
    for f in fields(cls):
        t = hints[f.name]
        sub = _dataclass_of(t)
        if sub is not None:
            sub_node = node(sub)
            default = f.default_factory() if f.default_factory is not MISSING else f.default
            if default is None:
                out.append((f.name, sub_node | None, field(default=None)))
            else:
                vals = {g.name: getattr(default, g.name) for g in fields(sub)}
                typ = sub_node | None if type(None) in typing.get_args(t) else sub_node  # (null switches it off)
                out.append((f.name, typ, field(default_factory=lambda s=sub_node, v=vals: _build(s, v))))
            continue
        if f.default_factory is not MISSING:
            out.append((f.name, t, field(default_factory=f.default_factory)))
        else:
            out.append((f.name, t, field(default=f.default)))
    made = dataclasses.make_dataclass(name or f"{cls.__name__}Node", [*extra, *out])
    if not extra:
        _NODES[cls] = made
    return made


def _build(node_cls: type, values: dict):
    """An instance of a mirror node from a frozen dataclass's values (nested ones mirrored)."""
    kw = {}
    for f in fields(node_cls):
        v = values[f.name]
        kw[f.name] = _build(_NODES[type(v)], {g.name: getattr(v, g.name) for g in fields(v)}) \
            if is_dataclass(v) and type(v) in _NODES else v
    return node_cls(**kw)


def _controller(name: str, cfg: type) -> type:
    extra = (("name", str, field(default=name)),
             ("robust", node(RobustConfig), field(default_factory=lambda: _build(node(RobustConfig), {
                 f.name: getattr(RobustConfig(), f.name) for f in fields(RobustConfig)}))),
             ("shield", node(ShieldConfig), field(default_factory=node(ShieldConfig))))
    return node(cfg, f"{name.capitalize()}ControllerNode", extra)


def _perception(target: str, cfg: type) -> type:
    base = [(f.name, typing.get_type_hints(c)[f.name], field(default=f.default)) for c in (TaskConfig, NoiseConfig)
            for f in fields(c)]
    return node(cfg, f"{cfg.__name__}Node", (("_target_", str, field(default=target)), *base))


def register() -> None:
    """Store every group option's defaults in Hydra's ConfigStore (idempotent)."""
    cs = ConfigStore.instance()
    cs.store(group="scene", name="default", node=node(SceneConfig))
    cs.store(group="render", name="default", node=node(RenderConfig))
    cs.store(group="robot", name="default", node=node(RobotConfig))
    cs.store(group="disturb", name="default", node=node(DisturbConfig))
    cs.store(group="eval", name="default", node=node(EvalConfig))
    for name, cfg in (("paper", PaperConfig), ("servo", ServoConfig), ("metric", MetricConfig)):
        cs.store(group="controller", name=name, node=_controller(name, cfg))
    cs.store(group="perception", name="oracle", node=_perception("eyels.sim.oracle.OraclePerception", OracleConfig))
    cs.store(group="perception", name="learned",
             node=_perception("eyels.perception.learned.LearnedPerception", LearnedConfig))


register()
