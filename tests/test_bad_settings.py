"""A bad setting fails before any work, naming the key and the allowed values (one line, exit code 2 on the CLI)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from eyels.closed_loop import CONFIG_ERRORS, compose_config
from eyels.runner import make_payload

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("override, key", [
    ("controller.unc_sigmas=nan", "controller.unc_sigmas"),
    ("controller.linear_unc_frac=-1", "controller.linear_unc_frac"),
    ("controller.max_retreats=-1", "controller.max_retreats"),
    ("controller.widen_ratio=nan", "controller.widen_ratio"),
    ("controller.max_widen=-2", "controller.max_widen"),
    ("scene.target_margin_mm=nan", "scene.target_margin_mm"),
    ("scene.target_margin_mm=-0.5", "scene.target_margin_mm"),
    ("scene.start_tip_jitter_mm=-1", "scene.start_tip_jitter_mm"),
    ("scene.image_size=100000", "scene.image_size"),
    ("eval.seed=-3", "eval.seed"),
    ("eval.gif_episode=99", "eval.gif_episode"),
    ("eval.gif_episode=-1", "eval.gif_episode"),
    ("controller.shield.max_step_mm=0", "controller.shield.max_step_mm"),
    ("+made_up=1", "made_up"),
    ("controller.innovation_px=nan", "controller.innovation_px"),
    ("disturb.eye_amp_mm=-1", "disturb.eye_amp_mm"),
    ("disturb.frame_fault_prob=nan", "disturb.frame_fault_prob"),
    ("render.gamma=0", "render.gamma"),
])
def test_a_bad_number_fails_by_name_before_any_episode(override, key):
    cfg = compose_config(["controller=servo", "perception=oracle", "eval.num_targets=2", override])
    with pytest.raises(CONFIG_ERRORS, match=key.replace(".", r"\.")):
        make_payload(cfg)


def test_the_defaults_pass_the_same_checks():
    make_payload(compose_config(["controller=servo", "perception=oracle", "eval.num_targets=2"]))


def test_the_cli_prints_one_line_and_exits_2(tmp_path):
    env = {**os.environ, "NO_ALBUMENTATIONS_UPDATE": "1", "MPLBACKEND": "Agg"}
    r = subprocess.run([sys.executable, "-m", "eyels.closed_loop", "perception=oracle", "eval.num_targets=2",
                        "scene.target_margin_mm=nan", f"out_dir={tmp_path / 'o'}", f"hydra.run.dir={tmp_path / 'h'}"],
                       cwd=ROOT, env=env, capture_output=True, text=True, timeout=120)
    assert r.returncode == 2
    assert "scene.target_margin_mm = nan is out of range" in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "o" / "results.csv").exists()


def test_summary_json_is_strict_json(tmp_path):
    import json
    import math

    from eyels.io import write_json

    write_json(tmp_path / "s.json", {"a": math.nan, "b": [1.0, math.inf], "c": {"d": -math.inf, "e": 2}})
    text = (tmp_path / "s.json").read_text()
    assert "NaN" not in text and "Infinity" not in text
    assert json.loads(text) == {"a": None, "b": [1.0, None], "c": {"d": None, "e": 2}}


def test_written_files_get_the_umask_mode_not_0600(tmp_path):
    import os

    from eyels.io import write_text

    write_text(tmp_path / "a.txt", "x")
    mask = os.umask(0)
    os.umask(mask)
    assert (tmp_path / "a.txt").stat().st_mode & 0o777 == 0o666 & ~mask


def test_a_checkpoint_with_nan_weights_or_a_bad_input_size_is_refused(tmp_path):
    import torch

    from eyels.perception.checkpoint import SegmenterError, load_checkpoint

    blob = torch.load(ROOT / "checkpoints/segmenter.pt", map_location="cpu", weights_only=False)
    k = next(k for k, v in blob["state_dict"].items() if v.is_floating_point())
    bad = {**blob, "state_dict": {**blob["state_dict"], k: blob["state_dict"][k] * float("nan")}}
    torch.save(bad, tmp_path / "nan.pt")
    with pytest.raises(SegmenterError, match="non-finite weights"):
        load_checkpoint(tmp_path / "nan.pt")
    torch.save({**blob, "input_size": 7}, tmp_path / "size.pt")
    with pytest.raises(SegmenterError, match="input_size 7"):
        load_checkpoint(tmp_path / "size.pt")
    load_checkpoint(ROOT / "checkpoints/segmenter.pt")  # the shipped one passes


@pytest.mark.parametrize("over, key", [("val_fraction=0", "val_fraction"), ("num_textures=abc", "num_textures"),
                                       ("image_size=100000", "image_size")])
def test_generate_refuses_a_bad_setting_before_writing(over, key, tmp_path):
    from hydra import compose, initialize_config_dir

    import eyels.configs  # noqa: F401  (the scene/ and render/ defaults generate.yaml names)
    from eyels.scene import SceneError
    from eyels.train.dataset import spec_from

    with initialize_config_dir(config_dir=str(ROOT / "configs"), version_base="1.3"):
        cfg = compose(config_name="generate", overrides=[over, f"out_dir={tmp_path / 'd'}"])
    with pytest.raises(SceneError, match=key):
        spec_from(cfg)
    assert not (tmp_path / "d").exists()
