"""Segmenter training and evaluation (the work behind ``python train/seg.py``, Hydra).

``train_segmenter(cfg, out_dir)``: render (or load cached) frames → augment → train CE + Dice
against soft labels at the net's resolution (area-averaged full-frame masks) → validate on a
held-out seed → write ``cfg.checkpoint`` and its model card. A CSV log of loss and validation
metrics and a resumable ``last.pt`` live in ``out_dir``.

``evaluate_checkpoint(cfg, out_dir)``: the checkpoint on frames of ``data.seed`` → ``metrics.json``.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import os
import time
from pathlib import Path

import cv2
import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf
from torch.nn import functional as F
from tqdm import tqdm

from eyels.io import write_json, write_text, write_with
from eyels.config_keys import known_fields
from eyels.perception.features import FeatureConfig, extract_features
from eyels.perception.model import CLASS_NAMES, NUM_CLASSES, build_model, count_parameters
from eyels.train.seg_data import CACHE_VERSION, KEYPOINT_ORDER, FrameSet, build_augment, frame_set
from eyels.train.seg_metrics import SegMetrics, keypoint_summary
from eyels.perception.refine import refined_logits
from eyels.perception.segmenter import Segmenter, measure_fps, preprocess, refine_config, upsample_logits, zoom_net, zoom_windows
from eyels.perception.checkpoint import library_versions, save_checkpoint
from eyels.perception.learned import resolve_checkpoint
from eyels.perception.checkpoint import load_checkpoint
from eyels.resume import checkpoint_digest

TIP, SHADOW_TIP, TROCAR = KEYPOINT_ORDER.index("cannula_tip"), KEYPOINT_ORDER.index("cannula_shadow_tip"), \
    KEYPOINT_ORDER.index("trocar")


class TrainResumeError(ValueError):
    """A training state to resume from that cannot be used."""


def _model_cfg(cfg: DictConfig) -> tuple[dict, int]:
    m = OmegaConf.to_container(cfg.model, resolve=True)
    size = int(m.pop("input_size"))
    if not 32 <= size <= 4096:
        raise ValueError(f"model.input_size = {size}; allowed: an integer in [32, 4096]")
    return m, size


def _frames(cfg: DictConfig, seed: int, n: int, progress: bool = True) -> FrameSet:
    scene = OmegaConf.to_container(cfg.scene, resolve=True) if "scene" in cfg else {}
    render = OmegaConf.to_container(cfg.render, resolve=True) if cfg.get("render") else {}
    return frame_set(cfg.data.source, int(seed), int(n), scene, render, cfg.data.get("cache_dir"),
                     size=int(scene.get("image_size", 512)) if cfg.data.source == "render"
                     else int(cfg.data.get("synthetic_size", 128)), progress=progress,
                     frames_per_texture=int(cfg.data.get("frames_per_texture", 20)),
                     ray_fraction=float(cfg.data.get("ray_fraction", 0.0)),
                     loop_fraction=float(cfg.data.get("loop_fraction", 0.0)),
                     loop_runs=_loop_runs(cfg.data.get("loop_runs")),
                     rim_fraction=float(cfg.data.get("rim_fraction", 0.0)))


def _loop_runs(v):
    """``data.loop_runs``: null, or a list of override lists (plain Python lists)."""
    return None if v is None else OmegaConf.to_container(v, resolve=True) if OmegaConf.is_config(v) else v


def _class_weights(w) -> torch.Tensor | None:
    """``train.class_weights``: null, or one positive cross-entropy weight per class (CLASS_NAMES order)."""
    if w is None:
        return None
    w = [float(v) for v in w]
    if len(w) != NUM_CLASSES or not all(v > 0 for v in w):
        raise ValueError(f"train.class_weights = {w}; allowed: null or {NUM_CLASSES} positive numbers, "
                         f"one per class {list(CLASS_NAMES)}")
    return torch.tensor(w, dtype=torch.float32)


def dice_loss(logits: torch.Tensor, target: torch.Tensor, eps: float = 1.0) -> torch.Tensor:
    """1 − soft Dice averaged over the foreground classes (pooled over the batch).

    ``target``: (B, C, S, S) class fractions, or (B, S, S) labels.
    """
    p = logits.softmax(1)[:, 1:]
    if target.ndim == 3:
        target = F.one_hot(target, NUM_CLASSES).permute(0, 3, 1, 2).float()
    t = target[:, 1:]
    inter = (p * t).sum((0, 2, 3))
    den = p.sum((0, 2, 3)) + t.sum((0, 2, 3))
    return 1.0 - ((2 * inter + eps) / (den + eps)).mean()


def soft_target(mask: np.ndarray, size: int) -> np.ndarray:
    """(H, W) labels → (C, S, S) class fractions per net pixel (area average of the one-hot mask).

    The net is supervised at its own resolution with these soft labels: they keep the sub-pixel
    position of every boundary at a quarter of the cost of a full-frame loss.
    """
    onehot = (mask[..., None] == np.arange(NUM_CLASSES, dtype=mask.dtype)).astype(np.float32)
    if mask.shape != (size, size):
        onehot = cv2.resize(onehot, (size, size), interpolation=cv2.INTER_AREA)
    return onehot.transpose(2, 0, 1)


def zoom_crop(fs: FrameSet, i: int, size: int, rng: np.random.Generator, jitter_px: float):
    """A ``size`` px native-resolution crop of frame ``i`` (image, mask) centred on its cannula tip or shadow
    tip (one of the visible ones at random) moved by up to ``jitter_px`` (frame px) each way."""
    kp = fs.keypoints[i]
    vis = [k for k in (TIP, SHADOW_TIP) if kp[k, 2] > 0]
    n = fs.images.shape[1]
    c = kp[vis[int(rng.integers(len(vis)))], :2] if vis else np.array([n / 2.0, n / 2.0])
    (c0, r0), = zoom_windows([c + rng.uniform(-jitter_px, jitter_px, 2)], n, size, 0)  # as the zoom pass crops
    return fs.images[i][r0:r0 + size, c0:c0 + size], fs.masks[i][r0:r0 + size, c0:c0 + size]


def make_batch(fs: FrameSet, idx: np.ndarray, size: int, aug, rng: np.random.Generator, loss_size: str = "net",
               zoom_fraction: float = 0.0, zoom_jitter_px: float = 64.0):
    """Augmented (x (B,3,S,S) float, y) for frames ``idx``: y (B,C,S,S) soft labels at the net's size, or with
    ``loss_size="frame"`` (B,H,W) int64 labels at the frame's size. ``zoom_fraction`` of the samples (drawn
    from ``rng``) are :func:`zoom_crop` s of their frame (the net at the frame's own resolution); 0 draws nothing,
    so the batches of a run without zoom are unchanged."""
    xs, ys = [], []
    for i in idx:
        img, msk = fs.images[i], fs.masks[i]
        if zoom_fraction > 0 and fs.images.shape[1] > size and rng.random() < zoom_fraction:
            img, msk = zoom_crop(fs, int(i), size, rng, zoom_jitter_px)
        if aug is not None:
            # albumentations draws from its own seeded generator; reseed it from ours for determinism
            aug.set_random_seed(int(rng.integers(0, 2**31 - 1)))
            out = aug(image=img, mask=msk)
            img, msk = out["image"], out["mask"]
        xs.append(preprocess(img, size)[0])
        ys.append(soft_target(msk, size) if loss_size == "net" else msk.astype(np.int64))
    return torch.from_numpy(np.stack(xs)), torch.from_numpy(np.stack(ys))


def evaluate_frames(seg_fn, fs: FrameSet, fcfg: FeatureConfig = FeatureConfig(), full: bool = True,
                    progress: bool = False, zoom_fn=None) -> dict:
    """Metrics of ``seg_fn(image) -> (H, W, C) logits`` on ``fs``: IoU/Dice/mAP, tip and shadow-tip errors.

    The trocar for the tip orientation is the ground-truth trocar keypoint (it is hand-marked in use).
    ``full=False`` skips mAP (cheaper, for validation during training). ``zoom_fn(image, labels, centres) ->
    labels`` (e.g. :meth:`Segmenter.zoom_labels`): every figure is of the labels it returns around the tips found
    on the net's labels, as ``perception.zoom`` reads them (mAP scores stay the net's mean probabilities).
    """
    sm = SegMetrics()
    errs = {"tip": [], "shadow": [], "gt_tip": [], "gt_shadow": []}
    along = {"tip": [], "shadow": []}  # signed error along the found line's direction (px; > 0: beyond the truth)
    nvis = {"tip": 0, "shadow": 0}
    false_pos = {"tip": 0, "shadow": 0}
    for k in tqdm(range(len(fs)), desc="eval", disable=not progress, leave=False):
        logits = seg_fn(fs.images[k])
        pred = np.argmax(logits, axis=2).astype(np.uint8)
        kp = fs.keypoints[k]
        fov = tuple(float(v) for v in fs.fov[k])
        if zoom_fn is not None:
            f0 = extract_features(pred, kp[TROCAR, :2], fov=fov, cfg=fcfg)
            pred = zoom_fn(fs.images[k], pred, [f.tip for f in (f0.tip, f0.shadow) if f is not None])
        if full:
            e = np.exp(logits - logits.max(2, keepdims=True))
            probs = e / e.sum(2, keepdims=True)
        else:
            probs = None
        if full:
            sm.update(pred, fs.masks[k], probs)
        else:
            sm.iou.update(torch.from_numpy(pred.astype(np.int64))[None],
                          torch.from_numpy(fs.masks[k].astype(np.int64))[None])
        fp = extract_features(pred, kp[TROCAR, :2], fov=fov, cfg=fcfg)
        fg = extract_features(fs.masks[k], kp[TROCAR, :2], fov=fov, cfg=fcfg) if full else None
        for name, j, attr in (("tip", TIP, "tip"), ("shadow", SHADOW_TIP, "shadow")):
            gt_xy, vis = kp[j, :2], kp[j, 2] > 0.5
            got = getattr(fp, attr)
            if vis:
                nvis[name] += 1
                if got is not None:
                    errs[name].append(float(np.linalg.norm(got.tip - gt_xy)))
                    if not got.stub:
                        along[name].append(float((got.tip - gt_xy) @ got.direction))
                if fg is not None and getattr(fg, attr) is not None:
                    errs["gt_" + name].append(float(np.linalg.norm(getattr(fg, attr).tip - gt_xy)))
            elif got is not None:
                false_pos[name] += 1
    if full:
        out = sm.compute()
    else:
        out = {"iou": dict(zip(CLASS_NAMES, map(float, sm.iou.compute().tolist())))}
    out["tip_px"] = keypoint_summary(errs["tip"], nvis["tip"])
    out["shadow_tip_px"] = keypoint_summary(errs["shadow"], nvis["shadow"])
    for name, key in (("tip", "tip_px"), ("shadow", "shadow_tip_px")):
        out[key]["along_median"] = float(np.median(along[name])) if along[name] else None
    out["tip_px"]["false_positives"] = false_pos["tip"]
    out["shadow_tip_px"]["false_positives"] = false_pos["shadow"]
    if full:
        out["gt_mask_tip_px"] = keypoint_summary(errs["gt_tip"], nvis["tip"])
        out["gt_mask_shadow_tip_px"] = keypoint_summary(errs["gt_shadow"], nvis["shadow"])
    out["num_frames"] = len(fs)
    return out


def _torch_seg_fn(model: torch.nn.Module, size: int, refine=None):
    """``image -> (H, W, C)`` logits of ``model`` at the frame's size, refined per ``refine`` (``cfg.refine``)."""
    rc = refine_config(refine)

    def fn(image: np.ndarray) -> np.ndarray:
        with torch.inference_mode():
            lg = model(torch.from_numpy(preprocess(image, size)))[0].numpy()
        return refined_logits(image, upsample_logits(lg, image.shape[:2]), rc)
    return fn


def warmup_fraction(warmup: float, steps: int) -> float:
    """``train.warmup`` as OneCycleLR's ``pct_start`` for a run of ``steps`` steps: at least two warm-up steps (at most
    3/4 of the run). torch divides by pct_start · steps − 1, so one warm-up step exactly (10 steps at 0.1) crashes; a
    run of 20 steps or more at the default 0.1 is unchanged."""
    if not 0.0 <= warmup < 1.0:
        raise ValueError(f"train.warmup = {warmup}; allowed: 0 ≤ warmup < 1 (fraction of train.steps)")
    return min(max(warmup, 2.0 / steps), 0.75)


def _init_weights(model: torch.nn.Module, init, model_cfg: dict, size: int) -> dict | None:
    """``train.init``: start from this checkpoint's weights (fine-tuning) instead of a random init; it must
    have the configured model and input size. Returns {path, sha1} of the file (None: random init)."""
    if init in (None, ""):
        return None

    path = resolve_checkpoint(str(init))
    if not Path(path).is_file():
        raise FileNotFoundError(f"train.init = {str(init)!r}: no such checkpoint; point it at an existing one "
                                "(e.g. train.init=checkpoints/segmenter.pt, the shipped net) or leave it empty for a random init")
    blob = load_checkpoint(path)
    if dict(blob["model_cfg"]) != dict(model_cfg) or int(blob["input_size"]) != int(size):
        raise ValueError(f"train.init = {str(init)!r} holds model {blob['model_cfg']} at input {blob['input_size']} px, "
                         f"but the config asks for {model_cfg} at {size} px: pick the matching model=... or another init")
    model.load_state_dict(blob["state_dict"])
    return {"path": str(init), "sha1": checkpoint_digest({"checkpoint": str(init)})}


def train_segmenter(cfg: DictConfig, out_dir: str | Path) -> dict:
    """Train per ``cfg`` (see configs/seg.yaml); returns the held-out metrics."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    tc = cfg.train
    torch.set_num_threads(int(cfg.threads))
    model_cfg, size = _model_cfg(cfg)
    for key, lo in (("steps", 1), ("batch_size", 1), ("val_every", 1), ("save_every", 1), ("log_every", 1)):
        if int(tc[key]) < lo:
            raise ValueError(f"train.{key} = {tc[key]}; allowed: an integer ≥ {lo}")
    if not float(tc.lr) > 0:
        raise ValueError(f"train.lr = {tc.lr}; allowed: > 0")
    class_w = _class_weights(tc.get("class_weights"))  # checked before any frame is rendered
    refine = refine_config(cfg.get("refine"))  # (as is this)
    loss_size = str(tc.get("loss_size", "net"))
    if loss_size not in ("net", "frame"):
        raise ValueError(f"train.loss_size = {loss_size!r}; allowed: 'net' (soft labels at the net's input size) "
                         "or 'frame' (the logits upsampled to the frame, against its labels)")
    zoom_fraction, zoom_jitter = float(tc.get("zoom_fraction", 0.0)), float(tc.get("zoom_jitter_px", 64.0))
    if not 0.0 <= zoom_fraction <= 1.0:
        raise ValueError(f"train.zoom_fraction = {zoom_fraction}; allowed: [0, 1] (the share of native-resolution crops)")
    if zoom_fraction > 0 and loss_size == "frame":
        raise ValueError("train.zoom_fraction > 0 needs train.loss_size = net (a crop has no frame-size labels)")
    if not zoom_jitter >= 0.0:
        raise ValueError(f"train.zoom_jitter_px = {zoom_jitter}; allowed: ≥ 0 (frame px)")
    steps = int(tc.steps)
    pct_start = warmup_fraction(float(tc.get("warmup", 0.1)), steps)
    t_data = time.perf_counter()
    train_fs = _frames(cfg, cfg.data.seed, cfg.data.num_frames)
    val_fs = _frames(cfg, cfg.val.seed, cfg.val.num_frames)
    data_s = time.perf_counter() - t_data
    torch.manual_seed(int(cfg.seed))
    model = build_model(**model_cfg)
    init = _init_weights(model, tc.get("init"), model_cfg, size)
    model = model.to(memory_format=torch.channels_last)
    opt = torch.optim.AdamW(model.parameters(), lr=float(tc.lr), weight_decay=float(tc.weight_decay))
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=float(tc.lr), total_steps=steps,
                                                pct_start=pct_start)
    aug = build_augment(OmegaConf.to_container(tc.augment, resolve=True) if tc.get("augment") else None, size)
    cfg_yaml = OmegaConf.to_yaml(cfg, resolve=True)
    # what a resumed run must share with the interrupted one (not the stop condition itself)
    key_cfg = OmegaConf.to_container(cfg, resolve=True)
    key_cfg["train"] = {k: v for k, v in key_cfg["train"].items() if k not in ("max_minutes", "resume")}
    key_cfg.pop("out_dir", None)
    key_cfg["data_version"] = CACHE_VERSION  # frames of another data version are another run
    resume_key = json.dumps(key_cfg, sort_keys=True, default=str)
    last = out_dir / "last.pt"
    step, elapsed, best = 0, 0.0, None
    if bool(tc.resume) and last.is_file():
        try:
            st = torch.load(last, map_location="cpu", weights_only=False)
        except Exception as e:  # (a torn write from before atomic saves, a disk error): name it, do not guess
            raise TrainResumeError(f"train.resume = true but {str(last)!r} cannot be read ({type(e).__name__}: "
                                   f"{e}); delete it to start afresh, or set train.resume=false") from None
        if not isinstance(st, dict) or not {"model", "opt", "sched", "step", "elapsed"} <= set(st):
            raise TrainResumeError(f"train.resume = true but {str(last)!r} is not a training state of this "
                                   "program; delete it to start afresh, or set train.resume=false")
        if st.get("resume_key") == resume_key:
            model.load_state_dict(st["model"])
            opt.load_state_dict(st["opt"])
            sched.load_state_dict(st["sched"])
            step, elapsed = int(st["step"]), float(st["elapsed"])
            print(f"resumed from {last} at step {step}")
        else:
            print(f"{last} was written with another config: starting afresh")
    log_path = out_dir / "log.csv"
    fields = ["step", "elapsed_s", "lr", "loss", "ce", "dice"] + [f"val_iou_{c}" for c in CLASS_NAMES[1:]] + \
        ["val_tip_median", "val_tip_p95", "val_shadow_median", "val_shadow_p95"]
    if step == 0 or not log_path.is_file():
        with open(log_path, "w", newline="") as f:
            csv.writer(f).writerow(fields)
    else:  # rows logged after the state was saved are logged again from it: drop them
        kept = [r for r in csv.reader(log_path.read_text().splitlines()) if r and (r[0] == "step" or
                                                                                 int(r[0]) <= step)]
        buf = io.StringIO()
        csv.writer(buf).writerows(kept)
        write_text(log_path, buf.getvalue())

    def log(row: dict) -> None:
        with open(log_path, "a", newline="") as f:
            csv.writer(f).writerow([row.get(k, "") for k in fields])

    def save_state() -> None:
        st = {"model": model.state_dict(), "opt": opt.state_dict(), "sched": sched.state_dict(), "step": step,
              "elapsed": elapsed + (time.perf_counter() - t0), "resume_key": resume_key}
        write_with(last, lambda tmp: torch.save(st, tmp))

    def validate() -> dict:
        model.eval()
        m = evaluate_frames(_torch_seg_fn(model, size, refine), val_fs, full=False)
        model.train()
        return m

    model.train()
    t0 = time.perf_counter()
    bs = int(tc.batch_size)
    run_ce = run_dice = None
    bar = tqdm(total=steps, initial=step, desc="train seg", dynamic_ncols=True)
    while step < steps:
        rng = np.random.default_rng([int(cfg.seed), step])
        idx = rng.integers(0, len(train_fs), bs)
        x, y = make_batch(train_fs, idx, size, aug, rng, loss_size, zoom_fraction, zoom_jitter)
        x = x.contiguous(memory_format=torch.channels_last)
        logits = model(x)
        if loss_size == "frame":
            # upsampled as the segmenter does (half-pixel centres); the CE weighted per pixel and averaged over
            # pixels, the soft labels' convention
            logits = F.interpolate(logits, size=y.shape[-2:], mode="bilinear", align_corners=False)
            ce = F.cross_entropy(logits, y, weight=class_w, reduction="none").mean()
        else:
            ce = F.cross_entropy(logits, y, weight=class_w)
        dl = dice_loss(logits, y)
        loss = ce + float(tc.dice_weight) * dl
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        step += 1
        run_ce = ce.item() if run_ce is None else 0.9 * run_ce + 0.1 * ce.item()
        run_dice = dl.item() if run_dice is None else 0.9 * run_dice + 0.1 * dl.item()
        bar.update(1)
        bar.set_postfix(ce=f"{run_ce:.3f}", dice=f"{run_dice:.3f}")
        row = None
        max_min = tc.get("max_minutes")
        stop = max_min is not None and (elapsed + time.perf_counter() - t0) > 60 * float(max_min)
        if step % int(tc.log_every) == 0 or step == steps or stop:
            row = {"step": step, "elapsed_s": f"{elapsed + time.perf_counter() - t0:.1f}",
                   "lr": f"{sched.get_last_lr()[0]:.3g}", "loss": f"{run_ce + float(tc.dice_weight) * run_dice:.4f}",
                   "ce": f"{run_ce:.4f}", "dice": f"{run_dice:.4f}"}
        if step % int(tc.val_every) == 0 or step == steps:
            m = validate()
            row = row or {"step": step, "elapsed_s": f"{elapsed + time.perf_counter() - t0:.1f}"}
            for c in CLASS_NAMES[1:]:
                row[f"val_iou_{c}"] = f"{m['iou'][c]:.4f}"
            for key, name in (("tip_px", "val_tip"), ("shadow_tip_px", "val_shadow")):
                row[f"{name}_median"] = m[key]["median"]
                row[f"{name}_p95"] = m[key]["p95"]
            tqdm.write(f"step {step}: IoU " + " ".join(f"{c}={m['iou'][c]:.3f}" for c in CLASS_NAMES[1:]) +
                       f" | tip med {m['tip_px']['median']} shadow med {m['shadow_tip_px']['median']}")
        if row is not None:
            log(row)
        if step % int(tc.save_every) == 0 or step == steps:
            save_state()
        if stop:
            tqdm.write(f"train.max_minutes = {max_min} reached at step {step}: stopping early")
            save_state()
            break
    bar.close()
    train_s = elapsed + time.perf_counter() - t0
    model.eval()
    t_eval = time.perf_counter()
    metrics = evaluate_frames(_torch_seg_fn(model, size, refine), val_fs, full=True)
    eval_s = time.perf_counter() - t_eval
    meta = {"train_seconds": round(train_s, 1), "data_seconds": round(data_s, 1), "eval_seconds": round(eval_s, 1),
            "steps_done": step, "steps": steps, "parameters": count_parameters(model),
            "data": {"source": cfg.data.source, "seed": int(cfg.data.seed), "num_frames": int(cfg.data.num_frames)},
            "val": {"seed": int(cfg.val.seed), "num_frames": int(cfg.val.num_frames)}, "threads": int(cfg.threads),
            "refine": dataclasses.asdict(refine)}
    if init is not None:
        meta["init"] = init
    ckpt = Path(cfg.checkpoint)
    model = model.to(memory_format=torch.contiguous_format)
    save_checkpoint(ckpt, model, model_cfg, size, metrics=metrics, train_meta=meta, train_cfg=cfg_yaml)
    write_json(out_dir / "metrics.json", {**metrics, **meta})
    write_text(ckpt.with_suffix(".md"), model_card(metrics, meta, cfg_yaml, ckpt, model_cfg, size))
    print(f"wrote {ckpt} ({ckpt.stat().st_size / 1e6:.2f} MB) and {ckpt.with_suffix('.md')} "
          f"after {train_s / 60:.1f} min of training")
    return {**metrics, **meta}


def _fmt(v, nd: int = 3) -> str:
    return "—" if v is None else (f"{v:.{nd}f}" if isinstance(v, float) else str(v))


_GUIDE_NAMES = {"value": "value channel", "grey": "grey level"}
NOTES_BEGIN, NOTES_END = "<!-- notes: kept by update_card -->", "<!-- /notes -->"


def card_notes(card: str) -> str:
    """The hand-written block of a model card, from ``NOTES_BEGIN`` to ``NOTES_END`` inclusive ("" if none)."""
    i, j = card.find(NOTES_BEGIN), card.find(NOTES_END)
    return card[i:j + len(NOTES_END)] if 0 <= i < j else ""


def model_card(metrics: dict, meta: dict, cfg_yaml: str, ckpt: Path, model_cfg: dict, size: int,
               eval_note: str = "", notes: str = "") -> str:
    """Markdown model card: metrics, config, data seeds, training time, library versions; ``notes`` (a
    hand-written block, see :func:`card_notes`) after the metrics."""
    v = library_versions()
    rc = metrics.get("refine") or meta.get("refine") or {"mode": "none"}
    refined = ("" if rc["mode"] == "none" else
               " The figures below are of the probabilities refined against the frame's edges "
               f"(`eyels.perception.refine`, {rc['mode']} filter, radius {rc['radius_px']:g} px at 1024, eps {rc['eps']:g}, "
               f""
               f"the target's plane guided by the {_GUIDE_NAMES[rc.get('target_guide', 'value')]}, the others by the value channel).")
    rows = "\n".join(f"| {c} | {_fmt(metrics['iou'][c])} | {_fmt(metrics.get('dice', {}).get(c))} |"
                     for c in CLASS_NAMES)
    kp = "\n".join(
        f"| {name} | {_fmt(metrics[k]['median'], 2)} | {_fmt(metrics[k]['p95'], 2)} | {_fmt(metrics[k].get('found_rate'))} "
        f"| {_fmt(metrics.get('gt_mask_' + k, {}).get('median'), 2)} | {_fmt(metrics.get('gt_mask_' + k, {}).get('p95'), 2)} |"
        for name, k in (("cannula tip", "tip_px"), ("shadow tip", "shadow_tip_px")))
    return f"""# Segmenter model card (`{ckpt.name}`)

A compact U-Net (`eyels.perception.model.UNet`, {meta['parameters']:,} parameters, no pretrained weights) for the
five classes of docs/ARCHITECTURE.md, Frames, run on the frame area-resized to {size}×{size}; its logits are upsampled bilinearly to the
frame. Tips come from the masks (`eyels.perception.features`), not from a keypoint head.{refined}

Model config: `{json.dumps(model_cfg)}`

## Held-out metrics (seed {meta['val']['seed']}, {metrics.get('num_frames')} frames){eval_note}

| class | IoU | Dice |
|---|---|---|
{rows}

mask mAP50 = {_fmt(metrics.get('map50'))}, mAP50-95 = {_fmt(metrics.get('map50_95'))} (pycocotools segm, one instance per class
per frame, mean over the 4 foreground classes).

| keypoint (px at the frame size) | median | p95 | found | GT-mask median | GT-mask p95 |
|---|---|---|---|---|---|
{kp}
{chr(10) + notes + chr(10) if notes else ""}
## Training

- data: {meta['data']['source']} frames, seed {meta['data']['seed']}, {meta['data']['num_frames']} frames
  (rendering / cache load took {meta['data_seconds']} s)
- training: {meta['steps_done']} of {meta['steps']} steps in **{meta['train_seconds'] / 60:.1f} min** wall time on
  {meta['threads']} threads (shared machine), final evaluation {meta['eval_seconds']} s
- libraries: {', '.join(f'{k} {val}' for k, val in v.items())}

<details><summary>full config</summary>

```yaml
{cfg_yaml}```
</details>
"""


def eval_feature_config(overrides) -> FeatureConfig:
    """The mask → tip extraction for ``mode=eval``: the library default with ``features.*`` overrides
    (e.g. ``features.rim_stubs=true``, as ``perception=learned`` uses); unknown keys fail by name."""
    d, _ = known_fields(FeatureConfig, overrides, "features", ValueError)
    return FeatureConfig(**d).validate()


def evaluate_checkpoint(cfg: DictConfig, out_dir: str | Path) -> dict:
    """``mode=eval``: the checkpoint on ``data.num_frames`` frames of ``data.seed`` → ``out_dir/metrics.json``."""
    out_dir = Path(out_dir)
    torch.set_num_threads(int(cfg.threads))
    seg = Segmenter(cfg.checkpoint, backend=str(cfg.backend), threads=int(cfg.threads), refine=cfg.get("refine"))
    fs = _frames(cfg, cfg.data.seed, cfg.data.num_frames)
    fcfg = eval_feature_config(cfg.get("features"))
    zoom_fn = None
    if cfg.get("zoom_checkpoint"):  # the zoom pass of perception.zoom, with this net (the coarse one: checkpoint)
        zseg = zoom_net(cfg.zoom_checkpoint, seg, backend=str(cfg.backend), threads=int(cfg.threads))
        zoom_fn = zseg.zoom_labels  # (its margin: the frame's zoom_margin_px, as perception.zoom's)
    t = time.perf_counter()
    m = evaluate_frames(seg.frame_logits, fs, fcfg, full=True, progress=True, zoom_fn=zoom_fn)
    m["eval_seconds"] = round(time.perf_counter() - t, 1)
    m["frames_per_s"] = measure_fps(seg)
    m["frames_per_s_batch8"] = measure_fps(seg, n=10, batch=8)
    other = "onnx" if str(cfg.backend) == "torch" else "torch"
    m["frames_per_s_by_backend"] = {str(cfg.backend): m["frames_per_s"],
                                    other: measure_fps(Segmenter(cfg.checkpoint, backend=other,
                                                                 threads=int(cfg.threads)))}
    # per-frame cost of the whole perception step: preprocess + net + upsample + argmax + features
    kp = fs.keypoints[0]
    t = time.perf_counter()
    n = min(len(fs), 30)
    for k in range(n):
        lab = seg.predict(fs.images[k])
        extract_features(lab, kp[TROCAR, :2], fov=tuple(float(v) for v in fs.fov[k]))
    m["perception_frames_per_s"] = float(n / (time.perf_counter() - t))
    m.update({"checkpoint": str(cfg.checkpoint), "zoom_checkpoint": cfg.get("zoom_checkpoint"),
              "backend": str(cfg.backend), "threads": int(cfg.threads),
              "data": {"source": cfg.data.source, "seed": int(cfg.data.seed), "num_frames": int(cfg.data.num_frames)},
              "input_size": seg.input_size, "versions": library_versions(),
              "features": {k: v for k, v in (cfg.get("features") or {}).items()},
              "refine": dataclasses.asdict(seg.refine)})
    write_json(out_dir / "metrics.json", m)
    print(json.dumps({k: m[k] for k in ("iou", "map50", "map50_95", "tip_px", "shadow_tip_px", "frames_per_s",
                                        "frames_per_s_by_backend")}, indent=1))
    if cfg.get("update_card"):
        _card_with_eval(Path(cfg.get("zoom_checkpoint") or cfg.checkpoint), m, cfg)  # the zoom net's card: its figures
    return m


def _card_with_eval(ckpt: Path, m: dict, cfg: DictConfig) -> None:
    """Rewrite the checkpoint's model card with these held-out figures as its headline, keeping its
    hand-written notes block (:func:`card_notes`)."""

    card = ckpt.with_suffix(".md")
    notes = card_notes(card.read_text()) if card.is_file() else ""
    blob = load_checkpoint(ckpt)
    meta = dict(blob.get("train_meta") or {})
    meta["val"] = {"seed": int(cfg.data.seed), "num_frames": int(cfg.data.num_frames)}
    fps = m.get("frames_per_s_by_backend", {})
    loop = f"data.loop_fraction={cfg.data.get('loop_fraction', 0.0):g} "  # which frames: random poses (0), closed-loop ones
    zoom = cfg.get("zoom_checkpoint")
    extra = "".join(f"+features.{k}={str(v).lower() if isinstance(v, bool) else v} "
                    for k, v in (cfg.get("features") or {}).items())
    extra += "" if m["refine"]["mode"] == "guided" else f"refine.mode={m['refine']['mode']} "
    note = (f"\n\nMeasured with `python train/seg.py mode=eval checkpoint={cfg.checkpoint} "
            + (f"zoom_checkpoint={zoom} " if zoom else "")
            + f"data.seed={cfg.data.seed} data.num_frames={cfg.data.num_frames} {loop}{extra}out_dir=... "
            f"update_card=true` ({m['threads']} threads)"
            + ("; every figure of the zoom pass: the windows around the tips found on the labels of "
               f"`{cfg.checkpoint}` relabelled by this net at the frame's own resolution. " if zoom else ". ")
            + (f"`{cfg.checkpoint}`" if zoom else "Net")
            + f" alone at {m['input_size']}×{m['input_size']}, batch 1: "
            + ", ".join(f"{k} {v:.0f} frames/s" for k, v in fps.items())
            + ("; its" if zoom else ";") + " whole perception step (resize + net + upsample + "
            + ("" if m["refine"]["mode"] == "none" else "refinement + ")
            + f"argmax + tips, torch): "
            f"{m['perception_frames_per_s']:.0f} frames/s. The training-time validation (seed "
            f"{blob.get('train_meta', {}).get('val', {}).get('seed')}) is in `metrics` inside the checkpoint.")
    text = model_card(m, meta, blob.get("train_cfg", ""), ckpt, dict(blob["model_cfg"]), int(blob["input_size"]),
                      eval_note=note, notes=notes)
    write_text(card, text)


def run(cfg: DictConfig, out_dir: str | Path) -> dict:
    if cfg.mode == "train":
        return train_segmenter(cfg, out_dir)
    if cfg.mode == "eval":
        return evaluate_checkpoint(cfg, out_dir)
    raise ValueError(f"mode = {cfg.mode!r}; allowed: 'train', 'eval'")

