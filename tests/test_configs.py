"""configs/: the YAML files hold overrides only, and every key they set exists in the config dataclass it overrides
(the dataclasses are the one source of defaults, eyels/configs.py); every group option and experiment composes and
builds; a made-up key or experiment fails by name."""

from __future__ import annotations

import shutil
import typing
from dataclasses import fields, is_dataclass, make_dataclass
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir
from hydra.core.global_hydra import GlobalHydra
from hydra.errors import ConfigCompositionException, MissingConfigException
from omegaconf import OmegaConf

from eyels.closed_loop import CONFIG_DIR, compose_config
from eyels.control.light import LightControlConfig
from eyels.control.metric import MetricConfig
from eyels.control.paper import PaperConfig
from eyels.control.robust import RobustConfig
from eyels.control.servo import ServoConfig
from eyels.control.shield import ShieldConfig
from eyels.perception.features import FeatureConfig
from eyels.perception.learned import LearnedConfig
from eyels.perception.noisy import NoiseConfig
from eyels.perception.refine import RefineConfig
from eyels.render import RenderConfig
from eyels.runner import EvalConfig, TaskConfig, make_payload
from eyels.scene import SceneConfig
from eyels.sim.oracle import OracleConfig
from eyels.sim.robot import RobotConfig
from eyels.train.dataset import PoseSampling

EXPERIMENTS = sorted(p.stem for p in (CONFIG_DIR / "experiment").glob("*.yaml"))
#: experiments that do not compose today, by a bug in eyels/configs.py (node(): a nested dataclass field typed
#: ``X | None`` with a non-None default is mirrored as ``X``, so ``controller.robust.temporal: null`` is refused)
CONTROLLERS = {"paper": PaperConfig, "servo": ServoConfig, "metric": MetricConfig}
PERCEPTIONS = {"eyels.sim.oracle.OraclePerception": OracleConfig,
               "eyels.perception.learned.LearnedPerception": LearnedConfig}
#: dict-typed fields whose keys are another dataclass's fields
DICT_FIELDS = {(LearnedConfig, "features"): FeatureConfig, (LearnedConfig, "floating_features"): FeatureConfig,
               (LearnedConfig, "refine"): RefineConfig}


def _dataclass_of(t):
    if is_dataclass(t):
        return t
    return next((a for a in typing.get_args(t) if is_dataclass(a)), None)


def unknown_keys(d: dict, schema, path: str) -> list[str]:
    """The keys of ``d`` (a YAML mapping, nested) no field of ``schema`` has. ``schema``: a dataclass, a tuple of them
    (a key of any one; e.g. a perception's own config and the runner's task keys), or a dict key → sub-schema (None:
    a leaf)."""
    out = []
    for k, v in d.items():
        where = f"{path}.{k}" if path else str(k)
        if isinstance(schema, dict):
            if k not in schema:
                out.append(where)
            elif schema[k] is not None and isinstance(v, dict):
                out += unknown_keys(v, schema[k], where)
            continue
        classes = schema if isinstance(schema, tuple) else (schema,)
        owner = next((c for c in classes if k in {f.name for f in fields(c)}), None)
        if owner is None:
            out.append(where)
            continue
        sub = DICT_FIELDS.get((owner, k)) or _dataclass_of(typing.get_type_hints(owner)[k])
        if sub is not None and isinstance(v, dict):
            out += unknown_keys(v, sub, where)
    return out


def controller_schema(name: str) -> dict:
    return {"name": None, "robust": RobustConfig, "shield": ShieldConfig,
            **{f.name: None for f in fields(CONTROLLERS[name])}}


_TargetKey = make_dataclass("TargetKey", [("_target_", str)])  # the perception's _target_
_DefaultsKey = make_dataclass("DefaultsKey", [("defaults", list)])  # a group option's own defaults list


def perception_schema(target: str) -> tuple:
    return (PERCEPTIONS[target], TaskConfig, NoiseConfig, _TargetKey)


def global_schema(cfg) -> dict:
    """The root of a composed closed-loop config: each group's dataclass (the controller and perception the
    composition chose)."""
    return {"defaults": None, "out_dir": None, "hydra": None, "scene": SceneConfig, "render": RenderConfig,
            "robot": RobotConfig, "eval": EvalConfig, "controller": controller_schema(cfg.controller.name),
            "perception": perception_schema(cfg.perception._target_)}


def _yaml(path: Path) -> dict:
    return OmegaConf.to_container(OmegaConf.load(path), resolve=False)


def _package(path: Path) -> str | None:
    first = path.read_text().splitlines()[0]
    return first.split("@package", 1)[1].strip() if "@package" in first else None


# --------------------------------------------------------------------------- the checker itself


def test_the_key_check_finds_a_made_up_key_at_any_depth():
    cfg = compose_config(["perception=learned", "controller=servo"])
    good = {"perception": {"zoom": False, "trocar": "estimated", "noise_px": 1.0,
                           "features": {"rim_stubs": True}, "refine": {"mode": "guided"}},
            "controller": {"standoff_mm": 0.2, "robust": {"temporal": {"jacobian": "tip"},
                                                          "light_control": {"mode": "off"}}, "shield": {}},
            "robot": {"latency_frames": 1}, "eval": {"seed": 3}, "out_dir": "x"}
    assert unknown_keys(good, global_schema(cfg), "") == []
    bad = {"perception": {"zoom": False, "zooom": True, "features": {"rim_stub": True}},
           "controller": {"standof_mm": 0.2, "robust": {"temporal": {"jacobain": "tip"}}},
           "robot": {"latency": 1}, "outdir": "x"}
    assert sorted(unknown_keys(bad, global_schema(cfg), "")) == [
        "controller.robust.temporal.jacobain", "controller.standof_mm", "outdir", "perception.features.rim_stub",
        "perception.zooom", "robot.latency"]
    # a key of another controller, or of the other perception, is no key of this one
    assert unknown_keys({"controller": {"sigma_app": 10.0}}, global_schema(cfg), "") == ["controller.sigma_app"]
    assert unknown_keys({"perception": {"occlusion": False}}, global_schema(cfg), "") == ["perception.occlusion"]


# --------------------------------------------------------------------------- the closed loop's files


def _choices(path: Path) -> dict:
    """The controller and perception an experiment file selects (its own defaults list, and the experiments it
    extends), as closed_loop.yaml's defaults would leave them otherwise."""
    out = {"controller": "paper", "perception": "oracle"}
    for e in _yaml(path).get("defaults", []):
        if isinstance(e, str) and e != "_self_":  # another experiment it extends
            out.update(_choices(path.parent / f"{e}.yaml"))
        elif isinstance(e, dict):
            for k, v in e.items():
                group = k.replace("override", "").strip().lstrip("/")
                if group in out:
                    out[group] = v
    return out


@pytest.mark.parametrize("name", EXPERIMENTS)
def test_every_experiment_is_short_and_its_keys_exist_in_their_dataclasses(name):
    path = CONFIG_DIR / "experiment" / f"{name}.yaml"
    assert len(path.read_text().splitlines()) <= 30, f"{path.name}: overrides only (≤ 30 lines)"
    assert _package(path) == "_global_"
    ch = _choices(path)
    target = {"oracle": "eyels.sim.oracle.OraclePerception", "learned": "eyels.perception.learned.LearnedPerception"}
    schema = global_schema(OmegaConf.create({"controller": {"name": ch["controller"]},
                                             "perception": {"_target_": target[ch["perception"]]}}))
    assert unknown_keys(_yaml(path), schema, "") == []


@pytest.mark.parametrize("name", EXPERIMENTS)
def test_every_experiment_composes_with_its_overrides_and_builds(name):
    path = CONFIG_DIR / "experiment" / f"{name}.yaml"
    cfg = compose_config([f"experiment={name}"])
    ch = _choices(path)
    assert cfg.controller.name == ch["controller"] and cfg.perception._target_.lower().endswith(
        f"{ch['perception']}perception")
    for key, value in _leaves(_yaml(path)):  # each override is in the composed config
        assert OmegaConf.select(cfg, key) == value, key
    make_payload(cfg)  # every component built from it (unknown keys and bad values fail here by name)


def _leaves(d: dict, prefix: str = ""):
    for k, v in d.items():
        if k == "defaults":
            continue
        key = f"{prefix}.{k}" if prefix else k
        if isinstance(v, dict) and v:
            yield from _leaves(v, key)
        else:
            yield key, v


def test_closed_loop_yaml_holds_the_defaults_list_and_the_run_folder_only():
    d = _yaml(CONFIG_DIR / "closed_loop.yaml")
    assert set(d) == {"defaults", "out_dir", "hydra"}
    groups = {next(iter(e)) for e in d["defaults"] if isinstance(e, dict)}
    assert groups == {"scene", "render", "robot", "disturb", "controller", "perception", "light_control", "eval",
                      "experiment"}
    for group in ("scene", "render", "robot", "disturb", "controller", "perception", "robust", "noise"):  # dataclasses'
        assert not (CONFIG_DIR / group).exists(), group


@pytest.mark.parametrize("path", sorted((CONFIG_DIR / "eval").glob("*.yaml")), ids=lambda p: p.stem)
def test_every_eval_option_key_exists_in_eval_config(path):
    d = _yaml(path)
    assert unknown_keys(d, (EvalConfig, _DefaultsKey), "eval") == []
    cfg = compose_config([f"eval={path.stem}"])
    for key, value in _leaves(d):
        assert cfg.eval[key] == value, key
    make_payload(cfg)


@pytest.mark.parametrize("path", sorted((CONFIG_DIR / "light_control").glob("*.yaml")), ids=lambda p: p.stem)
def test_every_light_control_option_key_exists_in_light_control_config(path):
    assert _package(path) == "controller.robust.light_control"
    d = _yaml(path)
    assert d and unknown_keys(d, LightControlConfig, "controller.robust.light_control") == []
    for ctrl in CONTROLLERS:
        cfg = compose_config([f"light_control={path.stem}", f"controller={ctrl}"])
        for key, value in d.items():
            assert cfg.controller.robust.light_control[key] == value, (ctrl, key)
        make_payload(cfg)


@pytest.mark.parametrize("controller", sorted(CONTROLLERS))
@pytest.mark.parametrize("perception", ["oracle", "learned"])
def test_every_group_option_composes_to_its_dataclass_and_builds(controller, perception):
    cfg = compose_config([f"controller={controller}", f"perception={perception}"])
    c, p = OmegaConf.to_container(cfg.controller), OmegaConf.to_container(cfg.perception)
    assert set(c) == set(controller_schema(controller))
    target = next(t for t, cls in PERCEPTIONS.items() if t.rsplit(".", 1)[1].lower().startswith(perception))
    assert p["_target_"] == target
    assert set(p) == {f.name for cls in perception_schema(target) for f in fields(cls)}
    for group, cls in (("scene", SceneConfig), ("render", RenderConfig), ("robot", RobotConfig),
                       ("eval", EvalConfig)):
        assert set(cfg[group]) == {f.name for f in fields(cls)}, group
    make_payload(cfg)


# --------------------------------------------------------------------------- made-up keys and names fail


def test_a_made_up_key_fails():
    with pytest.raises(ConfigCompositionException, match="made_up"):  # a key the structured config does not have
        compose_config(["controller.robust.made_up=1"])
    with pytest.raises(ConfigCompositionException, match="made_up"):
        compose_config(["perception=learned", "perception.made_up=1"])
    # forced in with +: the component's config fails by name when the run is built
    for key, match in (("controller.made_up", "unknown controller config key"),
                       ("controller.robust.light_control.made_up", "unknown light_control config key"),
                       ("perception.made_up", "unknown perception config key"),
                       ("scene.made_up", "unknown scene config key"),
                       ("eval.made_up", "unknown eval config key")):
        with pytest.raises(Exception, match=rf"{match}\(s\) \['made_up'\]"):
            make_payload(compose_config([f"+{key}=1"]))
    with pytest.raises(Exception, match=r"unknown perception.features config key\(s\) \['made_up'\]"):
        make_payload(compose_config(["perception=learned", "+perception.features.made_up=1"]))


def test_a_made_up_key_in_an_experiment_file_fails_at_composition(tmp_path):
    conf = tmp_path / "configs"
    shutil.copytree(CONFIG_DIR, conf)
    (conf / "experiment" / "bad.yaml").write_text(
        "# @package _global_\ndefaults:\n  - override /controller: servo\ncontroller:\n  standof_mm: 0.2\n")
    (conf / "experiment" / "good.yaml").write_text(
        "# @package _global_\ndefaults:\n  - override /controller: servo\ncontroller:\n  standoff_mm: 0.2\n")
    assert not GlobalHydra.instance().is_initialized()
    with initialize_config_dir(config_dir=str(conf), version_base="1.3"):
        assert compose(config_name="closed_loop", overrides=["experiment=good"]).controller.standoff_mm == 0.2
        with pytest.raises(ConfigCompositionException, match="standof_mm"):
            compose(config_name="closed_loop", overrides=["experiment=bad"])


def test_an_unknown_experiment_fails_listing_the_valid_ones():
    with pytest.raises(MissingConfigException) as e:
        compose_config(["experiment=no_such_name"])
    msg = str(e.value)
    assert "experiment/no_such_name" in msg
    assert all(f"\t{name}\n" in msg + "\n" for name in EXPERIMENTS), msg
    with pytest.raises(MissingConfigException, match=r"(?s)Available options in 'controller'.*metric.*paper.*servo"):
        compose_config(["controller=no_such_controller"])


# --------------------------------------------------------------------------- the training side's files


def test_the_dataset_and_segmenter_files_keys_exist_in_their_dataclasses():
    gen = _yaml(CONFIG_DIR / "generate.yaml")
    assert unknown_keys(gen["scene"], SceneConfig, "scene") == []
    assert unknown_keys(gen["poses"], PoseSampling, "poses") == []
    seg = _yaml(CONFIG_DIR / "seg.yaml")
    assert unknown_keys(seg["refine"], RefineConfig, "refine") == []
    assert unknown_keys(seg["features"], FeatureConfig, "features") == []
    import eyels.configs  # noqa: F401  (the scene/ and render/ nodes the training side's defaults name)

    for name, over in (("generate", ["num_frames=2"]), ("seg", ["train=smoke"])):
        with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base="1.3"):
            cfg = compose(config_name=name, overrides=over)
        assert set(cfg.scene) == {f.name for f in fields(SceneConfig)}, name
    assert cfg.scene.image_size == SceneConfig().image_size


def test_two_runs_started_in_one_second_get_two_hydra_folders():
    def run_dir() -> str:
        GlobalHydra.instance().clear()
        with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base="1.3"):
            cfg = compose("closed_loop", return_hydra_config=True)
        return OmegaConf.to_container(cfg.hydra.run, resolve=True)["dir"]

    a, b = run_dir(), run_dir()  # (both within one second)
    assert a != b and a.startswith("outputs/closed_loop/")
