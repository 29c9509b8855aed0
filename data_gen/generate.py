"""Generate a labeled dataset of procedural microscope frames.

    python data_gen/generate.py num_frames=200 image_size=512 seed=1 out_dir=data/demo

Writes images/, masks/ (class maps), labels/ (YOLO-seg), meta/ + meta.jsonl, coco.json, dataset.yaml,
train.txt / val.txt and manifest.json into out_dir. A rerun resumes; the same seed gives the same bytes.
Settings: configs/generate.yaml (with the scene/ and render/ groups).
"""

from __future__ import annotations

import sys
from pathlib import Path

import hydra
from omegaconf import DictConfig

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without installing

import eyels.configs  # noqa: E402,F401  (registers the scene/ and render/ defaults)
from eyels.outdir import OutputFolderError  # noqa: E402
from eyels.train.dataset import generate  # noqa: E402


@hydra.main(config_path="../configs", config_name="generate", version_base="1.3")
def main(cfg: DictConfig) -> None:
    try:
        out = generate(cfg)
    except (ValueError, OutputFolderError) as e:  # a bad setting or folder: named, not a traceback
        print(f"[generate] error: {e}", file=sys.stderr)
        raise SystemExit(2) from None
    print(f"dataset: {out}")


if __name__ == "__main__":
    main()
