"""Dataset generation: files, metadata that re-derives every keypoint, COCO and YOLO exports,
determinism, resume after a kill, the Hydra entry point, bad config."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from hydra import compose, initialize_config_dir

from eyels.train import dataset as ds
from eyels.render import KEYPOINT_NAMES, keypoints_from_meta
from eyels.scene import SceneError

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning:pycocotools")


def _cfg(out: Path, n: int = 6, size: int = 96, seed: int = 3, extra=()):
    with initialize_config_dir(config_dir=str(ROOT / "configs"), version_base="1.3"):
        return compose("generate", overrides=[f"num_frames={n}", f"image_size={size}", f"seed={seed}",
                                              f"out_dir={out}", "progress=false", *extra])


def _files(out: Path) -> dict[str, bytes]:
    return {str(p.relative_to(out)): p.read_bytes() for p in sorted(out.rglob("*"))
            if p.is_file() and p.name != "manifest.json"}


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    out = tmp_path_factory.mktemp("ds") / "small"
    ds.generate(_cfg(out, n=8, size=128, seed=11))
    return out


def test_files_and_meta_fields(small):
    for sub, ext in (("images", "png"), ("masks", "png"), ("labels", "txt"), ("meta", "json")):
        assert len(list((small / sub).glob(f"*.{ext}"))) == 8
    man = json.loads((small / "manifest.json").read_text())
    assert man["status"] == "complete" and man["seed"] == 11 and man["config"]["num_frames"] == 8
    recs = ds.load_meta(small)
    assert [r["index"] for r in recs] == list(range(8))
    for r in recs:
        for key in ("image", "mask", "camera", "light", "rcm", "pose", "target", "keypoints"):
            assert key in r
        assert set(r["camera"]) >= {"z_mm", "focal_px", "size"}
        assert set(r["pose"]) == {"r_mm", "azimuth_deg", "polar_deg"}
        assert set(r["target"]) == {"xyz", "kind"} and len(r["light"]) == 3 and len(r["rcm"]) == 3
        assert set(r["keypoints"]) == set(KEYPOINT_NAMES)
        img = cv2.imread(str(small / r["image"]))
        m = cv2.imread(str(small / r["mask"]), cv2.IMREAD_UNCHANGED)
        assert img.shape == (128, 128, 3) and m.shape == (128, 128) and m.max() <= 4


def test_meta_recomputes_every_keypoint(small):
    for r in ds.load_meta(small):
        errs = ds.keypoint_errors(r)  # independent: the geometry of the recorded scene
        assert max(errs.values()) < 0.5, errs
        kp = keypoints_from_meta(r)  # and the renderer's own rule, visibility included
        for name in KEYPOINT_NAMES:
            assert np.linalg.norm(kp[name].xy - r["keypoints"][name]["xy"]) < 0.5
            assert kp[name].visible == r["keypoints"][name]["visible"]


def test_coco_loads_in_pycocotools(small):
    from pycocotools.coco import COCO

    coco = COCO(str(small / "coco.json"))
    assert sorted(coco.getCatIds()) == [1, 2, 3, 4]
    assert len(coco.getImgIds()) == 8
    for img_id in coco.getImgIds():
        info = coco.loadImgs(img_id)[0]
        m = cv2.imread(str(small / info["mask_file"]), cv2.IMREAD_UNCHANGED)
        for ann in coco.loadAnns(coco.getAnnIds(imgIds=img_id)):
            assert np.array_equal(coco.annToMask(ann).astype(bool), m == ann["category_id"])
            assert ann["area"] == (m == ann["category_id"]).sum()


def test_yolo_labels(small):
    text = (small / "dataset.yaml").read_text()
    assert "train: train.txt" in text and "0: cannula" in text and "3: target_shadow" in text
    listed = (small / "train.txt").read_text().split() + (small / "val.txt").read_text().split()
    assert all((small / p).is_file() for p in listed)
    for r in ds.load_meta(small):
        m = cv2.imread(str(small / r["mask"]), cv2.IMREAD_UNCHANGED)
        lines = (small / r["label"]).read_text().splitlines()
        drawn = np.zeros_like(m)
        for ln in lines:
            v = ln.split()
            cls = int(v[0])
            xy = np.asarray(v[1:], float).reshape(-1, 2)
            assert 0 <= cls <= 3 and len(xy) >= 3 and xy.min() >= 0 and xy.max() <= 1
            cv2.fillPoly(drawn, [np.round(xy * 128 - 0.5).astype(np.int32)], cls + 1)
        for cls in range(1, 5):
            a, b = drawn == cls, m == cls
            if b.sum() > 30:  # the polygons cover their class region (up to outline rounding)
                assert (a & b).sum() / b.sum() > 0.8


def test_same_seed_same_bytes(tmp_path, small):
    out = tmp_path / "again"
    ds.generate(_cfg(out, n=8, size=128, seed=11))
    assert _files(out) == _files(small)


def test_resume_after_kill(tmp_path, monkeypatch):
    ref = tmp_path / "ref"
    ds.generate(_cfg(ref, n=6, seed=5))
    out = tmp_path / "killed"
    real = ds.render_frame
    calls = {"n": 0}

    def dying(spec, renderer, k):
        calls["n"] += 1
        if calls["n"] == 4:
            raise KeyboardInterrupt("simulated kill")
        return real(spec, renderer, k)

    monkeypatch.setattr(ds, "render_frame", dying)
    with pytest.raises(KeyboardInterrupt):
        ds.generate(_cfg(out, n=6, seed=5))
    monkeypatch.setattr(ds, "render_frame", real)
    assert sum(ds.frame_done(out, k) for k in range(6)) == 3
    assert not (out / "meta.jsonl").exists()
    # a half-written leftover and a frame whose metadata never got written
    (out / "images" / ".000004.png.abc.png").write_bytes(b"\x89PNG half")
    (out / "images" / "000005.png").write_bytes(b"junk")
    done_before = {k: (out / f"images/{k:06d}.png").stat().st_mtime_ns for k in range(3)}
    rendered = []
    monkeypatch.setattr(ds, "render_frame", lambda s, r, k: (rendered.append(k), real(s, r, k))[1])
    ds.generate(_cfg(out, n=6, seed=5))
    assert rendered == [3, 4, 5]  # whole frames were skipped
    assert all((out / f"images/{k:06d}.png").stat().st_mtime_ns == t for k, t in done_before.items())
    assert _files(out) == _files(ref)


def test_other_config_in_same_folder_is_refused(tmp_path):
    out = tmp_path / "d"
    ds.generate(_cfg(out, n=2, seed=1))
    with pytest.raises(SceneError, match="another config"):
        ds.generate(_cfg(out, n=2, seed=2))
    ds.generate(_cfg(out, n=3, seed=1))  # more frames of the same config: fine
    assert len(ds.load_meta(out)) == 3


@pytest.mark.parametrize("override,match", [
    ("num_frames=-1", "num_frames"),
    ("image_size=32", "image_size"),
    ("+bogus=1", "bogus"),
    ("poses.p_start_pose=2", "poses.p_start_pose"),
    ("render.noise_sigma=-3", "render.noise_sigma"),
])
def test_bad_config_fails_naming_the_field(tmp_path, override, match):
    with pytest.raises(ValueError, match=match):
        ds.generate(_cfg(tmp_path / "x", n=1, extra=(override,)))


def test_cli_entry_point(tmp_path):
    out = tmp_path / "cli"
    r = subprocess.run([sys.executable, str(ROOT / "data_gen" / "generate.py"), "num_frames=3", "image_size=96",
                        "seed=2", f"out_dir={out}", "progress=false"], cwd=tmp_path, capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    assert len(ds.load_meta(out)) == 3 and (out / "coco.json").is_file()
    bad = subprocess.run([sys.executable, str(ROOT / "data_gen" / "generate.py"), "num_frames=abc",
                          f"out_dir={tmp_path / 'bad'}"], cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert bad.returncode == 2 and "num_frames" in bad.stderr and "Traceback" not in bad.stderr


def test_texture_pool(tmp_path):
    out = tmp_path / "pool"
    ds.generate(_cfg(out, n=4, seed=1, extra=("num_textures=2",)))
    seeds = [r["texture_seed"] for r in ds.load_meta(out)]
    assert seeds[0] == seeds[2] and seeds[1] == seeds[3] and seeds[0] != seeds[1]


def test_a_folder_that_is_not_a_dataset_is_refused_and_a_users_files_survive(tmp_path):
    """generate writes into an empty folder or one of its own datasets: a folder with other files is refused before
    anything is touched; in its own dataset, ``overwrite=true`` deletes frames only and the start-up clean-up only
    its own temporaries (a ``.gitkeep`` stays)."""
    foreign = tmp_path / "mine"
    (foreign / "images").mkdir(parents=True)
    (foreign / "images" / ".gitkeep").write_text("")
    (foreign / "notes.md").write_text("my notes")
    with pytest.raises(SceneError, match="holds no EyeLS dataset"):
        ds.generate(_cfg(foreign, n=2))
    assert (foreign / "images" / ".gitkeep").exists() and not (foreign / "manifest.json").exists()
    out = tmp_path / "d"
    ds.generate(_cfg(out, n=2, seed=1))
    (out / "images" / ".gitkeep").write_text("")
    (out / "masks" / "my_mask_notes.txt").write_text("mine")
    ds.generate(_cfg(out, n=2, seed=2, extra=["overwrite=true"]))
    assert (out / "images" / ".gitkeep").exists() and (out / "masks" / "my_mask_notes.txt").exists()
    assert len(ds.load_meta(out)) == 2


def test_a_second_generator_on_the_same_folder_is_refused(tmp_path):
    from eyels.outdir import OutputFolderError, folder_lock

    out = tmp_path / "d"
    out.mkdir()
    with folder_lock(out):
        (out / ".lock").write_text("1")  # pid 1: a live process holds it
        with pytest.raises(OutputFolderError, match="in use"):
            ds.generate(_cfg(out, n=2))
