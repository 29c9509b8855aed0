"""Caches and resume keys follow a file's content, not its name: a fundus photograph replaced under the same path
is another run; a very large photograph is read reduced (bounded memory and time)."""

from __future__ import annotations

import cv2
import numpy as np

from eyels.render.cache import MAX_PHOTO_PX, load_photo
from eyels.resume import run_key


def _photo(path, seed: int, shape=(64, 80)):
    rng = np.random.default_rng(seed)
    cv2.imwrite(str(path), rng.integers(0, 255, (*shape, 3), dtype=np.uint8))


def test_the_resume_key_follows_the_photographs_content(tmp_path):
    p = tmp_path / "fundus.png"
    _photo(p, 0)
    payload = {"seed": 0, "render": {"texture_path": str(p)}, "perception": {}}
    k0 = run_key(payload)
    assert run_key(payload) == k0
    _photo(p, 1)
    assert run_key(payload) != k0


def test_the_frame_caches_key_follows_the_photographs_content(tmp_path):
    from eyels.train.seg_data import frame_set

    p = tmp_path / "fundus.png"
    _photo(p, 0, (128, 128))
    kw = dict(source="render", seed=0, num_frames=1, scene_cfg={"image_size": 64}, render_cfg={"texture_path": str(p)},
              cache_dir=tmp_path / "cache", size=64, progress=False)
    a = frame_set(**kw)
    _photo(p, 1, (128, 128))
    b = frame_set(**kw)
    assert len(list((tmp_path / "cache").glob("*.npz"))) == 2
    assert not np.array_equal(a.images, b.images)


def test_a_huge_photograph_is_read_reduced(tmp_path):
    p = tmp_path / "big.png"
    img = np.zeros((4800, 9000, 3), np.uint8)
    img[::50] = 200
    cv2.imwrite(str(p), img)
    out = load_photo(str(p))
    assert max(out.shape[:2]) <= MAX_PHOTO_PX and out.shape[1] > out.shape[0]
    assert out.dtype == np.float32 and out.max() > 0.05
