"""Segmenter metrics (docs/ARCHITECTURE.md, Metrics): per-class IoU and Dice (torchmetrics), COCO mask mAP (pycocotools),
keypoint errors (px).

IoU and Dice are *global*: pixels of every frame are pooled per class (torchmetrics
``MulticlassJaccardIndex(average=None)``, ``DiceScore(aggregation_level="global")``). For mAP each
class of a frame is one instance (its whole mask, ground truth and prediction alike; a class absent
from a frame has no instance); a prediction's score is the mean softmax probability of its class
over its mask. mAP50 and mAP50-95 are pycocotools' ``segm`` AP@0.50 and AP@[.50:.95] averaged over
the four foreground classes, with per-class values beside them.
"""

from __future__ import annotations

import contextlib
import io

import numpy as np
import torch
from pycocotools import mask as mask_utils
from pycocotools.coco import COCO
from pycocotools.cocoeval import COCOeval
from torchmetrics.classification import MulticlassJaccardIndex
from torchmetrics.segmentation import DiceScore

from eyels.perception.model import CLASS_NAMES, NUM_CLASSES


class SegMetrics:
    """Accumulates frames: ``update(pred_labels, gt_labels, scores)``; ``compute()`` → dict."""

    def __init__(self):
        self.iou = MulticlassJaccardIndex(num_classes=NUM_CLASSES, average=None)
        self.dice = DiceScore(num_classes=NUM_CLASSES, include_background=True, average="none",
                              aggregation_level="global", input_format="index")
        self.gt_anns: list[dict] = []
        self.dt_anns: list[dict] = []
        self.images: list[dict] = []

    def update(self, pred: np.ndarray, gt: np.ndarray, scores: np.ndarray | None = None) -> None:
        """``pred``/``gt``: (H, W) label masks; ``scores``: (H, W, C) class probabilities (for mAP)."""
        if pred.shape != gt.shape or pred.ndim != 2:
            raise ValueError(f"pred {pred.shape} and gt {gt.shape} must be equal (H, W) label masks")
        p = torch.from_numpy(np.ascontiguousarray(pred, np.int64))[None]
        g = torch.from_numpy(np.ascontiguousarray(gt, np.int64))[None]
        self.iou.update(p, g)
        self.dice.update(p, g)
        img_id = len(self.images) + 1
        H, W = gt.shape
        self.images.append({"id": img_id, "width": W, "height": H})
        for c in range(1, NUM_CLASSES):
            gm = gt == c
            if gm.any():
                rle = mask_utils.encode(np.asfortranarray(gm.astype(np.uint8)))
                self.gt_anns.append({"id": len(self.gt_anns) + 1, "image_id": img_id, "category_id": c,
                                     "segmentation": _rle_json(rle), "area": float(gm.sum()), "iscrowd": 0,
                                     "bbox": list(mask_utils.toBbox(rle))})
            pm = pred == c
            if pm.any():
                score = float(scores[..., c][pm].mean()) if scores is not None else 1.0
                rle = mask_utils.encode(np.asfortranarray(pm.astype(np.uint8)))
                self.dt_anns.append({"image_id": img_id, "category_id": c, "segmentation": _rle_json(rle),
                                     "score": score, "area": float(pm.sum()), "bbox": list(mask_utils.toBbox(rle))})

    def compute(self) -> dict:
        iou = self.iou.compute().tolist()
        dice = self.dice.compute().tolist()
        out = {"iou": dict(zip(CLASS_NAMES, map(float, iou))), "dice": dict(zip(CLASS_NAMES, map(float, dice)))}
        out.update(coco_map(self.images, self.gt_anns, self.dt_anns))
        return out


def _rle_json(rle: dict) -> dict:
    return {"size": list(rle["size"]), "counts": rle["counts"].decode("ascii")}


def coco_map(images: list[dict], gt_anns: list[dict], dt_anns: list[dict]) -> dict:
    """pycocotools segm evaluation → ``map50``, ``map50_95`` and per-class AP (NaN-free: absent = None)."""
    cats = [{"id": c, "name": CLASS_NAMES[c]} for c in range(1, NUM_CLASSES)]
    if not gt_anns:
        return {"map50": None, "map50_95": None, "ap_per_class": {}}
    gt = COCO()
    gt.dataset = {"images": images, "annotations": gt_anns, "categories": cats}
    with contextlib.redirect_stdout(io.StringIO()):
        gt.createIndex()
        dt = gt.loadRes(dt_anns) if dt_anns else COCO()
        if not dt_anns:
            return {"map50": 0.0, "map50_95": 0.0, "ap_per_class": {}}
        ev = COCOeval(gt, dt, iouType="segm")
        ev.params.maxDets = [1, 10, 100]
        ev.evaluate()
        ev.accumulate()
        ev.summarize()
    prec = ev.eval["precision"]  # [T, R, K, A, M]
    per = {}
    for k, cid in enumerate(ev.params.catIds):
        p = prec[:, :, k, 0, -1]
        if np.all(p < 0):
            continue
        per[CLASS_NAMES[cid]] = {"ap50": float(np.mean(p[0][p[0] > -1])), "ap50_95": float(np.mean(p[p > -1]))}
    return {"map50": float(ev.stats[1]), "map50_95": float(ev.stats[0]), "ap_per_class": per}


def keypoint_summary(errors: list[float], n_visible: int) -> dict:
    """Median and p95 (px) over the visible ground-truth keypoints that were found, plus the found rate."""
    e = np.asarray(errors, float)
    if e.size == 0:
        return {"median": None, "p95": None, "n": 0, "found_rate": 0.0 if n_visible else None}
    return {"median": float(np.median(e)), "p95": float(np.percentile(e, 95)), "max": float(e.max()),
            "n": int(e.size), "found_rate": float(e.size / max(n_visible, 1))}
