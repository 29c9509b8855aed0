"""Learned perception: built by Hydra like the closed loop does, reset/observe → Observation, errors."""

from __future__ import annotations

from dataclasses import replace
from functools import lru_cache
from pathlib import Path

import numpy as np
import pytest
import torch
from omegaconf import OmegaConf

from eyels.closed_loop import compose_config
from eyels.perception.features import FeatureConfig
from eyels.perception.learned import LearnedConfig, LearnedPerception, LearnedPerceptionError
from eyels.render import Renderer
from eyels.perception.model import build_model
from eyels.contracts import Observation
from eyels.perception.segmenter import SegmenterError
from eyels.perception.checkpoint import save_checkpoint
from eyels.runner import build_perception
from eyels.scene import SceneConfig, episode_rng, sample_scene
from helpers import SceneLearned

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = ROOT / "checkpoints" / "segmenter.pt"


@pytest.fixture()
def tiny_ckpt(tmp_path):
    torch.manual_seed(0)
    cfg = {"name": "unet", "channels": [8, 16], "unshuffle": 4, "enc_convs": 1, "dec_convs": 1}
    save_checkpoint(tmp_path / "tiny.pt", build_model(**cfg), cfg, 128)
    return tmp_path / "tiny.pt"


@lru_cache(maxsize=1)
def _learned_cfg() -> dict:
    """perception=learned as the closed loop composes it (the LearnedConfig defaults, the task and noise keys)."""
    return OmegaConf.to_container(compose_config(["perception=learned"]).perception, resolve=True)


def _perception(**over):
    """perception=learned built as the closed loop builds it (``over`` merged into the composed config, dicts key by
    key), fed frames of the tests' own scenes."""
    cfg = OmegaConf.to_container(OmegaConf.merge(OmegaConf.create(_learned_cfg()), over), resolve=True)
    return SceneLearned(build_perception(cfg))


def test_the_composed_config_is_the_dataclass_defaults():
    cfg = _learned_cfg()
    assert cfg["_target_"] == "eyels.perception.learned.LearnedPerception"
    d = LearnedConfig()
    for k in LearnedConfig.__dataclass_fields__:
        assert cfg[k] == getattr(d, k), k
    # the measured best learned setup is the default: the zoom net, the static target shadow, the shadow-tip bias
    assert d.zoom and d.zoom_checkpoint == "checkpoints/segmenter_zoom.pt" and d.static_target_shadow
    assert d.shadow_tip_bias_px == pytest.approx(1.6)
    assert not d.features["shadow_dir_edges"] and d.floating_features["stray_cannula_px"] == 40.0


def test_instantiate_reset_observe(tiny_ckpt):
    p = _perception(checkpoint=str(tiny_ckpt), threads=1, zoom_checkpoint=None)  # (the zoom pass with tiny's net)
    assert isinstance(p.inner, LearnedPerception)
    rng = episode_rng(3, 0)
    scene = sample_scene(rng, SceneConfig())
    p.reset(scene, rng)
    obs = p.observe(scene, rng)
    assert isinstance(obs, Observation) and obs.size == 512
    # hand marks, not the masks, give the static points
    from eyels.sim.marks import hand_marks

    m = hand_marks(scene)
    np.testing.assert_allclose(obs.target, m.target)
    np.testing.assert_allclose(obs.trocar, m.trocar)
    assert p.timings["frames"] == 1 and p.timings["segment"] > 0
    assert p.zoom and p.zoom_segmenter is p.segmenter and p.static_target_shadow
    # perception=learned's extraction: FeatureConfig with LearnedConfig's features, floating_features on top of them
    d = LearnedConfig()
    assert p.fcfg == replace(FeatureConfig(), **d.features)
    assert p.fcfg_floating == replace(p.fcfg, **d.floating_features)
    assert p.fcfg.light_line and p.fcfg.rim_stubs and p.fcfg.shaft_cap_fit and not p.fcfg.shadow_dir_edges
    assert p.fcfg.stub_ellipse and not p.fcfg_floating.stub_ellipse  # the cap's ellipse for retinal stubs only
    assert p.fcfg.min_partial_arc_deg == 45.0 and p.fcfg_floating.min_partial_arc_deg == 20.0
    assert p.fcfg_floating.stray_cannula_px == 40.0 and p.fcfg.stray_cannula_px == 0.0  # floating targets only
    assert not p.fcfg.hidden_cap and not p.fcfg_floating.hidden_cap
    p.set_trocar([1.0, 2.0])  # (an estimated trocar: the closed loop passes it in the marks)
    assert np.allclose(p.observe(scene, rng).trocar, [1, 2])


def test_truth_masks_and_the_shadow_gap():
    from eyels.perception.features import extract_features
    from eyels.perception.learned import shadow_gap_px
    from eyels.sim.marks import hand_marks
    p = _perception(masks="truth", checkpoint="does/not/matter.pt")  # no checkpoint is loaded
    assert p.segmenter is None
    rng = episode_rng(3, 0)
    scene = sample_scene(rng, SceneConfig())
    p.reset(scene, rng)
    obs = p.observe(scene, np.random.default_rng(0))
    frame = Renderer().render(scene, np.random.default_rng(0))
    f = extract_features(frame.mask, hand_marks(scene).trocar, fov=p._fov, cfg=p.fcfg, blobs=False)
    np.testing.assert_allclose(obs.tip, f.tip.tip)
    # the gap: only with a tip and shadow pixels but no shadow tip
    labels = np.zeros((64, 64), np.uint8)
    labels[10:20, 40:50] = 2
    tip = type("T", (), {"tip": np.array([30.0, 15.0])})()
    feats = type("F", (), {"tip": tip, "shadow": None})()
    assert shadow_gap_px(labels, feats) == pytest.approx(10.0)
    assert shadow_gap_px(labels, type("F", (), {"tip": tip, "shadow": tip})()) is None
    assert shadow_gap_px(np.zeros_like(labels), feats) is None
    # a speck nearer the tip than the shadow (fewer than min_px pixels) is no shadow
    labels[15, 33] = 2
    assert shadow_gap_px(labels, feats) == pytest.approx(10.0)
    assert shadow_gap_px(labels, feats, min_px=1) == pytest.approx(3.0)
    with pytest.raises(LearnedPerceptionError, match="perception.masks"):
        LearnedPerception(masks="magic")


@pytest.mark.parametrize("opts", [{"static_target_shadow": True},  # (the default)
                                  {"static_target_shadow": False, "floating_features": {"hidden_cap": True}}])
def test_static_target_shadow_region_is_taken_once_per_marks(opts):
    p = _perception(masks="truth", checkpoint="-", **opts)
    for k in range(20):  # a floating target whose shadow is in view
        rng = episode_rng(5, k)
        scene = sample_scene(rng, SceneConfig())
        if scene.target.kind == "floating":
            p.reset(scene, rng)
            p.observe(scene, np.random.default_rng(0))
            if p._ts_region is not None:
                break
    assert p._ts_taken and p._ts_region is not None and p._ts_region.sum() > 20
    region = p._ts_region
    p.observe(scene, np.random.default_rng(1))
    assert p._ts_region is region  # kept, not re-taken every frame
    p.reset(scene, rng)
    assert p._ts_region is None and not p._ts_taken  # new marks: taken again from the next frame
    plain = _perception(masks="truth", checkpoint="-", static_target_shadow=False,  # neither: no region
                        floating_features={"hidden_cap": False})
    plain.reset(scene, rng)
    plain.observe(scene, np.random.default_rng(0))
    assert not plain._ts_taken and plain._ts_region is None


def test_shadow_tip_bias_moves_floating_targets_band_tips_back_along_the_shadow():
    plain = _perception(masks="truth", checkpoint="-", shadow_tip_bias_px=0.0)
    biased = _perception(masks="truth", checkpoint="-", shadow_tip_bias_px=3.0)
    from eyels.train.seg_data import sample_pose_variety

    seen = set()
    for k in range(80):  # a floating and a retinal target, each with a pose whose shadow tip is seen from its band
        rng = episode_rng(9, k)
        scene = sample_pose_variety(rng, sample_scene(rng, SceneConfig()))
        if scene.target.kind in seen:
            continue
        plain.reset(scene, rng)
        a = plain.observe(scene, np.random.default_rng(0))
        if a.shadow_tip is None or a.shadow_stub:
            continue
        seen.add(scene.target.kind)
        biased.reset(scene, rng)
        b = biased.observe(scene, np.random.default_rng(0))
        np.testing.assert_allclose(a.tip, b.tip)  # the cannula tip stays
        if scene.target.kind == "floating":
            # 3 px at 1024 is 1.5 px of the 512 px frame, against the shadow's direction
            np.testing.assert_allclose(np.asarray(a.shadow_tip) - np.asarray(b.shadow_tip),
                                       1.5 * np.asarray(a.shadow_dir), atol=1e-9)
        else:  # retinal targets keep the raw tip (the safe side of the extrapolated retina)
            np.testing.assert_allclose(a.shadow_tip, b.shadow_tip)
    assert seen == {"floating", "retinal"}
    with pytest.raises(LearnedPerceptionError, match="shadow_tip_bias_px"):
        LearnedPerception(masks="truth", shadow_tip_bias_px=50.0)


def test_floating_features_apply_to_floating_targets_only():
    plain = _perception(masks="truth", checkpoint="-")
    # an override no component passes: nothing is visible, but only while the target floats
    blind = _perception(masks="truth", checkpoint="-", floating_features={"min_line_area": 1e9})
    seen = set()
    for k in range(40):
        rng = episode_rng(9, k)
        scene = sample_scene(rng, SceneConfig())
        if scene.target.kind in seen:
            continue
        plain.reset(scene, rng)
        a = plain.observe(scene, np.random.default_rng(0))
        if a.tip is None:
            continue
        seen.add(scene.target.kind)
        blind.reset(scene, rng)
        b = blind.observe(scene, np.random.default_rng(0))
        if scene.target.kind == "floating":
            assert b.tip is None and b.shadow_tip is None
        else:
            np.testing.assert_allclose(a.tip, b.tip)
            assert (a.shadow_tip is None) == (b.shadow_tip is None)
    assert seen == {"floating", "retinal"}
    with pytest.raises(LearnedPerceptionError, match="floating_features"):
        LearnedPerception(masks="truth", floating_features={"nope": 1})
    with pytest.raises(ValueError, match="light_line_min_deg"):
        LearnedPerception(masks="truth", floating_features={"light_line_min_deg": 0.0})


def test_errors(tiny_ckpt, tmp_path):
    with pytest.raises(SegmenterError, match="not found"):
        LearnedPerception(checkpoint=str(tmp_path / "missing.pt"))
    with pytest.raises(Exception, match="not found"):  # through Hydra, as the closed loop builds it
        _perception(checkpoint=str(tmp_path / "missing.pt"))
    with pytest.raises(LearnedPerceptionError, match=r"unknown perception config key\(s\) \['trocar'\]"):
        LearnedPerception(checkpoint=str(tiny_ckpt), trocar="given")  # (the closed loop's key, not the perception's)
    with pytest.raises(LearnedPerceptionError, match="unknown"):
        LearnedPerception(checkpoint=str(tiny_ckpt), colour="red")
    with pytest.raises(LearnedPerceptionError, match="features"):
        LearnedPerception(checkpoint=str(tiny_ckpt), features={"nope": 1})
    if (ROOT / LearnedConfig.zoom_checkpoint).is_file():  # the default zoom net is loaded, and must share the input
        with pytest.raises(Exception, match="zoom_checkpoint .* runs at 256 px, the segmenter at 128 px"):
            _perception(checkpoint=str(tiny_ckpt))
        off = _perception(checkpoint=str(tiny_ckpt), zoom=False)  # no zoom pass: the zoom net is not loaded
        assert not off.zoom and off.zoom_segmenter is off.segmenter


@pytest.mark.skipif(not SHIPPED.is_file(), reason="no shipped checkpoint")
@pytest.mark.parametrize("backend", ["torch", "onnx"])
def test_shipped_checkpoint_finds_the_tip(backend):
    """With the shipped weights the tip read off the masks is near the true projection."""
    from eyels import geometry as g

    p = _perception(backend=backend, threads=1)
    errs = []
    for k in range(4):
        rng = episode_rng(777, k)
        scene = sample_scene(rng, SceneConfig())
        p.reset(scene, rng)
        obs = p.observe(scene, rng)
        true = g.project(scene.camera, scene.tip)
        if obs.tip is not None:
            errs.append(np.linalg.norm(obs.tip - true))
    assert len(errs) >= 3 and np.median(errs) < 3.0, errs


def test_the_zoom_pass_relabels_around_the_tips_found_and_reads_the_tips_again(tiny_ckpt, tmp_path, monkeypatch):
    from eyels.perception.segmenter import Segmenter

    seen = {}
    truth = {}

    def predict(self, image):  # the frame's exact labels stand in for a trained net's
        return truth["mask"]

    def zoom_labels(self, image, labels, centres, margin_px=16):
        seen["centres"] = [np.asarray(c, float) for c in centres]
        seen["margin"] = margin_px
        out = labels.copy()
        out[labels == 2] = 0  # the zoomed labels show no cannula shadow
        return out

    orig_render = Renderer.render

    def render(self, scene, rng):
        f = orig_render(self, scene, rng)
        truth["mask"] = f.mask
        return f

    monkeypatch.setattr(Renderer, "render", render)
    monkeypatch.setattr(Segmenter, "predict", predict)
    monkeypatch.setattr(Segmenter, "zoom_labels", zoom_labels)
    plain = _perception(checkpoint=str(tiny_ckpt), threads=1, zoom=False)
    zoom = _perception(checkpoint=str(tiny_ckpt), threads=1, zoom=True, zoom_checkpoint=None)
    from eyels.train.seg_data import sample_pose_variety

    for k in range(40):
        rng = episode_rng(9, k)
        scene = sample_pose_variety(rng, sample_scene(rng, SceneConfig()))
        plain.reset(scene, rng)
        a = plain.observe(scene, episode_rng(5, k))
        if a.tip is not None and a.shadow_tip is not None and np.hypot(*(a.tip - a.shadow_tip)) > 250:
            break  # two windows
    zoom.reset(scene, rng)
    b = zoom.observe(scene, episode_rng(5, k))
    # the windows are centred on the tips read off the first labels, the features are those of the zoomed labels
    np.testing.assert_allclose(seen["centres"][0], a.tip)
    assert len(seen["centres"]) == 2 and seen["margin"] == 16  # 32 px at 1024 on a 512 px frame
    np.testing.assert_allclose(b.tip, a.tip)
    assert b.shadow_tip is None
    other = tmp_path / "other.pt"
    cfg = {"name": "unet", "channels": [8, 16], "unshuffle": 4, "enc_convs": 1, "dec_convs": 1}
    save_checkpoint(other, build_model(**cfg), cfg, 64)
    with pytest.raises(SegmenterError, match="perception.zoom_checkpoint .* runs at 64 px, the segmenter at 128 px"):
        LearnedPerception(checkpoint=str(tiny_ckpt), zoom=True, zoom_checkpoint=str(other))
