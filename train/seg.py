"""Train or evaluate the segmenter (Hydra): ``python train/seg.py [mode=eval checkpoint=PATH ...]``.

Config: configs/seg.yaml (groups model/, train/, scene/, render/). The work is in
:mod:`eyels.train.seg_train`.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the checkout's eyels, not an installed one
os.environ.setdefault("NO_ALBUMENTATIONS_UPDATE", "1")
os.environ.setdefault("MPLBACKEND", "Agg")

import hydra  # noqa: E402
from hydra.core.hydra_config import HydraConfig  # noqa: E402
from omegaconf import DictConfig  # noqa: E402

import eyels.configs  # noqa: E402,F401  (registers the scene/ and render/ defaults)
from eyels.outdir import OutputFolderError  # noqa: E402
from eyels.perception.checkpoint import SegmenterError  # noqa: E402
from eyels.train.seg_train import run  # noqa: E402


@hydra.main(version_base="1.3", config_path="../configs", config_name="seg")
def main(cfg: DictConfig) -> None:
    out_dir = cfg.out_dir if cfg.get("out_dir") else HydraConfig.get().runtime.output_dir
    try:
        run(cfg, out_dir)
    except (ValueError, OutputFolderError, SegmenterError) as e:  # a bad setting or file: named, not a traceback
        print(f"[seg] error: {e}", file=sys.stderr)
        raise SystemExit(2) from None


if __name__ == "__main__":
    main()
