"""train/seg.py: a smoke training run, resume after an interruption, mode=eval's metrics.json, the CLI.

Synthetic toy frames (no renderer) and the tiny model keep these fast; the rendered-data path is
exercised by `python train/seg.py train=smoke` (CI) and the shipped checkpoint's evaluation.
"""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir

from eyels.train.seg_train import evaluate_checkpoint, train_segmenter

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = str(ROOT / "configs")


def _cfg(tmp: Path, *extra: str):
    with initialize_config_dir(config_dir=CONFIGS, version_base="1.3"):
        return compose("seg", overrides=["train=smoke", "data.source=synthetic", "data.cache_dir=null",
                                         "data.num_frames=8", "val.num_frames=3", "threads=1",
                                         f"checkpoint={tmp / 'seg.pt'}", *extra])


def test_default_config_composes():
    with initialize_config_dir(config_dir=CONFIGS, version_base="1.3"):
        cfg = compose("seg")
    assert cfg.mode == "train" and cfg.model.name == "unet" and cfg.data.source == "render"
    assert cfg.checkpoint == "checkpoints/segmenter.pt" and cfg.train.steps >= 100 and cfg.threads == 2
    with initialize_config_dir(config_dir=CONFIGS, version_base="1.3"):
        smoke = compose("seg", overrides=["train=smoke"])
    assert smoke.train.name == "smoke" and smoke.data.num_frames < 50 and "checkpoints/" not in smoke.checkpoint
    with initialize_config_dir(config_dir=CONFIGS, version_base="1.3"):
        zoom = compose("seg", overrides=["train=zoom", "checkpoint=checkpoints/segmenter_zoom.pt"])
    # the zoom net: the shipped net fine-tuned on crops only, the rest of the default schedule
    assert zoom.train.init == "checkpoints/segmenter.pt" and zoom.train.zoom_fraction == 1.0
    assert zoom.train.batch_size == cfg.train.batch_size and cfg.train.zoom_fraction == 0.0


def test_smoke_train_writes_checkpoint_card_log_and_resumes(tmp_path):
    out = tmp_path / "run"
    m = train_segmenter(_cfg(tmp_path, "train.steps=6", "train.val_every=3", "train.log_every=2"), out)
    assert (tmp_path / "seg.pt").is_file() and (tmp_path / "seg.md").is_file()
    card = (tmp_path / "seg.md").read_text()
    assert "IoU" in card and "torch" in card and "seed" in card
    rows = list(csv.DictReader(open(out / "log.csv")))
    assert [int(r["step"]) for r in rows] == [2, 3, 4, 6]
    assert rows[-1]["val_iou_cannula"] != "" and float(rows[0]["loss"]) > 0
    assert set(m["iou"]) >= {"cannula", "cannula_shadow", "target", "target_shadow"}
    # an interrupted run (max_minutes = 0 stops after one step) resumes where it stopped
    out2 = tmp_path / "run2"
    m1 = train_segmenter(_cfg(tmp_path, "train.steps=6", "train.max_minutes=0"), out2)
    assert m1["steps_done"] == 1
    m2 = train_segmenter(_cfg(tmp_path, "train.steps=6"), out2)
    assert m2["steps_done"] == 6
    steps = [int(r["step"]) for r in csv.DictReader(open(out2 / "log.csv"))]
    assert steps[0] == 1 and steps[-1] == 6 and len(steps) == len(set(steps))


def test_eval_mode_writes_metrics_json(tmp_path):
    train_segmenter(_cfg(tmp_path, "train.steps=3"), tmp_path / "run")
    cfg = _cfg(tmp_path, "mode=eval", "data.seed=5", "data.num_frames=4")
    evaluate_checkpoint(cfg, tmp_path / "ev")
    m = json.loads((tmp_path / "ev" / "metrics.json").read_text())
    for key in ("iou", "dice"):
        assert set(m[key]) == {"background", "cannula", "cannula_shadow", "target", "target_shadow"}
        assert all(0.0 <= v <= 1.0 for v in m[key].values())
    assert "map50" in m and "map50_95" in m
    for key in ("tip_px", "shadow_tip_px"):
        assert {"median", "p95"} <= set(m[key])
    assert m["frames_per_s"] > 0 and m["data"]["seed"] == 5 and m["num_frames"] == 4
    assert m["features"] == {}
    assert m["refine"] == {"mode": "guided", "radius_px": 8.0, "eps": 1e-4, "target_guide": "grey"}  # every evaluation's
    assert "refined against the frame's edges" in (tmp_path / "seg.md").read_text()


def test_update_card_keeps_the_hand_written_notes(tmp_path):
    from eyels.train.seg_train import NOTES_BEGIN, NOTES_END

    train_segmenter(_cfg(tmp_path, "train.steps=2"), tmp_path / "run")
    card = tmp_path / "seg.md"
    notes = f"{NOTES_BEGIN}\nTrained as v9 from a hand-picked config.\n{NOTES_END}"
    card.write_text(card.read_text().replace("## Training", notes + "\n\n## Training"))
    evaluate_checkpoint(_cfg(tmp_path, "mode=eval", "data.seed=5", "data.num_frames=3", "update_card=true"), tmp_path / "ev")
    text = card.read_text()
    assert "Held-out metrics (seed 5, 3 frames)" in text and text.count(notes) == 1
    assert text.index(notes) < text.index("## Training")


def test_eval_feature_overrides():
    from eyels.train.seg_train import eval_feature_config

    assert eval_feature_config(None).rim_stubs is False
    assert eval_feature_config({"rim_stubs": True, "min_partial_arc_deg": 45.0}).rim_stubs is True
    with pytest.raises(ValueError, match=r"unknown features config key\(s\) \['rim_stub'\]; allowed: "):
        eval_feature_config({"rim_stub": True})


def test_bad_values_fail_early(tmp_path):
    with pytest.raises(ValueError, match="train.steps"):
        train_segmenter(_cfg(tmp_path, "train.steps=0"), tmp_path / "r")
    with pytest.raises(ValueError, match="data.source"):
        train_segmenter(_cfg(tmp_path, "data.source=camera"), tmp_path / "r")
    for bad in ("[1,1,1,2]", "[1,1,1,2,0]"):
        with pytest.raises(ValueError, match=r"train.class_weights = .*5 positive numbers, one per class"):
            train_segmenter(_cfg(tmp_path, f"train.class_weights={bad}"), tmp_path / "r")
    from eyels.perception.segmenter import SegmenterError

    with pytest.raises(SegmenterError, match="refine.mode = 'bilateral'"):
        train_segmenter(_cfg(tmp_path, "refine.mode=bilateral"), tmp_path / "r")
    with pytest.raises(ValueError, match="train.warmup = 1.5"):
        train_segmenter(_cfg(tmp_path, "train.warmup=1.5"), tmp_path / "r")
    with pytest.raises(FileNotFoundError, match=r"train.init = .*no_such.pt.*: no such checkpoint"):
        train_segmenter(_cfg(tmp_path, f"train.init={tmp_path / 'no_such.pt'}"), tmp_path / "r")
    assert not (tmp_path / "r").exists() or not any((tmp_path / "r").iterdir())  # failed before writing


def test_one_cycle_schedule_works_for_any_run_length():
    """torch's OneCycleLR divides by pct_start · steps − 1: 10 steps at warm-up 0.1 crashed; long runs keep the
    configured warm-up."""
    from eyels.train.seg_train import warmup_fraction

    for steps in range(1, 41):
        for warmup in (0.0, 0.05, 0.1, 0.5, 0.9):
            pct = warmup_fraction(warmup, steps)
            assert pct * steps >= 1.5 or pct == 0.75
            opt = torch.optim.SGD([torch.nn.Parameter(torch.zeros(1))], lr=0.1)
            sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=0.1, total_steps=steps, pct_start=pct)
            for _ in range(steps):
                opt.step()
                sched.step()
    assert warmup_fraction(0.1, 2400) == 0.1 and warmup_fraction(0.1, 20) == 0.1 and warmup_fraction(0.1, 10) == 0.2


def test_the_loss_at_the_frames_size_trains_and_bad_sizes_fail(tmp_path):
    from eyels.train.seg_data import synthetic_frames
    from eyels.train.seg_train import make_batch

    fs = synthetic_frames(0, 2, 64)
    rng = np.random.default_rng(0)
    x, y = make_batch(fs, np.array([0, 1]), 32, None, rng, "frame")
    assert x.shape == (2, 3, 32, 32) and y.shape == (2, 64, 64) and y.dtype == torch.int64
    np.testing.assert_array_equal(y.numpy(), np.stack(fs.masks))  # the frame's own labels, not resized
    x, y = make_batch(fs, np.array([0, 1]), 32, None, rng)
    assert y.shape == (2, 5, 32, 32) and torch.allclose(y.sum(1), torch.ones(2, 32, 32))
    m = train_segmenter(_cfg(tmp_path, "train.steps=4", "train.loss_size=frame"), tmp_path / "run")
    assert m["steps_done"] == 4
    rows = list(csv.DictReader(open(tmp_path / "run" / "log.csv")))
    assert all(float(r["loss"]) > 0 for r in rows if r["loss"])
    with pytest.raises(ValueError, match="train.loss_size = 'full'"):
        train_segmenter(_cfg(tmp_path, "train.loss_size=full"), tmp_path / "r")


def test_class_weights_weigh_the_cross_entropy():
    from torch.nn import functional as F

    from eyels.train.seg_train import _class_weights

    assert _class_weights(None) is None
    w = _class_weights([1, 1, 1, 3, 3])
    logits = torch.zeros(1, 5, 2, 2)
    y = F.one_hot(torch.tensor([[[3, 0], [0, 0]]]), 5).permute(0, 3, 1, 2).float()
    # soft (probability) targets: each pixel's CE is scaled by its class's weight, the mean is over pixels
    log5 = torch.log(torch.tensor(5.0)).item()
    assert F.cross_entropy(logits, y).item() == pytest.approx(log5)
    assert F.cross_entropy(logits, y, weight=w).item() == pytest.approx((3 + 1 + 1 + 1) / 4 * log5)


def test_cli_smoke(tmp_path):
    env = {**os.environ, "NO_ALBUMENTATIONS_UPDATE": "1", "MPLBACKEND": "Agg"}
    r = subprocess.run([sys.executable, "train/seg.py", "train=smoke", "data.source=synthetic", "data.cache_dir=null",
                        "data.num_frames=6", "val.num_frames=2", "train.steps=4", "threads=1",
                        f"checkpoint={tmp_path / 's.pt'}", f"out_dir={tmp_path / 'o'}",
                        f"hydra.run.dir={tmp_path / 'h'}"], cwd=ROOT, env=env, capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    assert (tmp_path / "s.pt").is_file() and (tmp_path / "o" / "metrics.json").is_file()


def test_eval_reports_the_signed_tip_bias_along_the_line():
    """``along_median``: a segmenter whose shadow reaches 2 px too far (the mask united with itself moved
    2 px along the shadow's direction) places the shadow tip 2 px beyond the truth; exact masks on it."""
    import cv2

    from eyels.perception.features import extract_line
    from eyels.train.seg_data import KEYPOINT_ORDER, frame_set
    from eyels.train.seg_train import evaluate_frames

    fs = frame_set("render", 3, 12, progress=False, frames_per_texture=12)
    trocar = KEYPOINT_ORDER.index("trocar")

    def seg(shift):
        order = iter(range(len(fs)))  # evaluate_frames segments the frames in order

        def fn(image):
            k = next(order)
            assert np.array_equal(image, fs.images[k])
            lab = fs.masks[k].copy()
            sh = (lab == 2).astype(np.uint8)
            line = extract_line(sh > 0, fs.keypoints[k, trocar, :2], fov=tuple(fs.fov[k]))
            if shift and line is not None:
                dx, dy = shift * line.direction
                moved = cv2.warpAffine(sh, np.float32([[1, 0, dx], [0, 1, dy]]), sh.shape[::-1], flags=cv2.INTER_NEAREST)
                lab[(moved > 0) & (lab == 0)] = 2
            return np.eye(5, dtype=np.float32)[lab] * 10.0
        return fn

    exact = evaluate_frames(seg(0.0), fs, full=False)
    long = evaluate_frames(seg(2.0), fs, full=False)
    assert exact["shadow_tip_px"]["n"] >= 3
    assert abs(exact["shadow_tip_px"]["along_median"]) < 0.5
    assert 1.5 < long["shadow_tip_px"]["along_median"] - exact["shadow_tip_px"]["along_median"] < 2.5
    assert long["tip_px"]["along_median"] == exact["tip_px"]["along_median"]  # the cannula's unchanged


def test_init_starts_from_a_checkpoints_weights_and_refuses_another_model(tmp_path):
    from eyels.perception.checkpoint import load_checkpoint

    first = tmp_path / "first"
    first.mkdir()
    train_segmenter(_cfg(first, "train.steps=2"), first / "run")
    w0 = load_checkpoint(first / "seg.pt")["state_dict"]
    # zero steps of learning (lr ~ 0): the fine-tune's weights are the init's, not a fresh random init
    m = train_segmenter(_cfg(tmp_path, "train.steps=1", "train.lr=1e-12", f"train.init={first / 'seg.pt'}"),
                        tmp_path / "run")
    w1 = load_checkpoint(tmp_path / "seg.pt")["state_dict"]
    conv = next(k for k in w0 if k.endswith("weight") and w0[k].ndim == 4)
    assert torch.allclose(w0[conv], w1[conv], atol=1e-6)
    assert m["init"]["path"] == str(first / "seg.pt") and len(m["init"]["sha1"]) == 40
    fresh = train_segmenter(_cfg(tmp_path, "train.steps=1", "train.lr=1e-12", "seed=5",
                                 f"checkpoint={tmp_path / 'fresh.pt'}"), tmp_path / "fresh")
    assert "init" not in fresh
    assert not torch.allclose(w0[conv], load_checkpoint(tmp_path / "fresh.pt")["state_dict"][conv], atol=1e-6)
    with pytest.raises(ValueError, match=r"train.init = .* holds model .* but the config asks for"):
        train_segmenter(_cfg(tmp_path, "model=unet", f"train.init={first / 'seg.pt'}"), tmp_path / "r")


def test_resume_drops_log_rows_past_the_saved_state_and_refuses_a_damaged_one(tmp_path):
    """A run killed after logging past its last save would log those steps again on resume: the rows after the saved
    step are dropped first. A truncated ``last.pt`` is an error naming it and the fix, not a traceback."""
    from eyels.train.seg_train import TrainResumeError

    out = tmp_path / "run"
    train_segmenter(_cfg(tmp_path, "train.steps=6", "train.max_minutes=0", "train.log_every=1"), out)
    with open(out / "log.csv", "a") as f:  # logged after the save, then killed
        f.write("2,0.1,0.001,1.0,1.0,0.5" + "," * 8 + "\n")
    train_segmenter(_cfg(tmp_path, "train.steps=6", "train.log_every=1"), out)
    steps = [int(r["step"]) for r in csv.DictReader(open(out / "log.csv"))]
    assert steps == [1, 2, 3, 4, 5, 6]
    (out / "last.pt").write_bytes((out / "last.pt").read_bytes()[:100])
    with pytest.raises(TrainResumeError, match="last.pt.*train.resume=false"):
        train_segmenter(_cfg(tmp_path, "train.steps=6", "train.log_every=1"), out)
