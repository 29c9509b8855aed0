"""Renderer labels: exact keypoints, shadow tip inside the shadow mask, labels equal a brute-force
per-pixel test, occlusion order, determinism, sizes, bad input."""

from __future__ import annotations

import numpy as np
import pytest

from eyels import geometry as g
from eyels.train.dataset import PoseSampling, sample_frame_scene
from eyels.render import (CLASS_NAMES, KEYPOINT_NAMES, Keypoint, RenderConfig,
                          RenderError, Renderer, keypoints, render_config_from)
from eyels.render import objects as ob
from eyels.scene import LightProbe, Scene, SceneConfig, Target, episode_rng, sample_scene

SEED = 20240


def _scenes(size: int, n: int, seed: int = SEED):
    cfg = SceneConfig(image_size=size, trocar_azimuth_jitter_deg=35.0, light_jitter_mm=0.6)
    return [sample_frame_scene(episode_rng(seed, k), cfg, PoseSampling()) for k in range(n)]


@pytest.fixture(scope="module")
def renderer():
    return Renderer(RenderConfig())


def test_api_names():
    assert CLASS_NAMES == ("background", "cannula", "cannula_shadow", "target", "target_shadow")
    assert KEYPOINT_NAMES == ("cannula_tip", "cannula_shadow_tip", "target", "target_shadow", "light_tip", "trocar")


def test_keypoints_are_exact_projections():
    for sc in _scenes(512, 40):
        kp = keypoints(sc)
        assert set(kp) == set(KEYPOINT_NAMES) and all(isinstance(v, Keypoint) for v in kp.values())
        t = np.asarray(sc.target.xyz)
        expect = {
            "cannula_tip": sc.tip,
            "cannula_shadow_tip": g.shadow_point(sc.L, sc.tip),
            "target": t,
            "target_shadow": t if sc.target.kind == "retinal" else g.shadow_point(sc.L, t),
            "light_tip": sc.L,
            "trocar": np.asarray(sc.rcm),
        }
        for name, p in expect.items():
            assert np.linalg.norm(kp[name].xy - g.project(sc.camera, p)) < 0.5
        if sc.target.kind == "retinal":
            assert np.allclose(kp["target"].xy, kp["target_shadow"].xy)


def test_shadow_tip_inside_shadow_mask_when_visible(renderer):
    seen = 0
    for k, sc in enumerate(_scenes(512, 40)):
        f = renderer.render(sc, episode_rng(SEED + 1, k))
        kp = f.keypoints["cannula_shadow_tip"]
        if kp.visible:
            c, r = np.round(kp.xy).astype(int)
            assert f.mask[r, c] == ob.CANNULA_SHADOW, (k, kp)
            seen += 1
        tip = f.keypoints["cannula_tip"]
        if tip.visible:
            c, r = np.round(tip.xy).astype(int)
            # the tip is on the cannula (or right at its cap's rim)
            win = f.mask[max(0, r - 1):r + 2, max(0, c - 1):c + 2]
            assert (win == ob.CANNULA).any(), (k, tip)
    assert seen >= 15  # most dataset frames show the shadow tip


def _brute_labels(sc: Scene):
    """Independent full-frame per-pixel tests (no footprints): object coverage and retina classes."""
    cam = sc.camera
    n = cam.size
    cols, rows = np.meshgrid(np.arange(n, dtype=float), np.arange(n, dtype=float))
    P = g.pixel_to_retina(cam, np.stack([cols, rows], -1)).reshape(-1, 3)
    fov = np.isfinite(P[:, 0]) & (P[:, 2] < 0) & g.in_visible_range(P)
    Pf = P[fov]
    C, L = cam.position, sc.L
    a, b = ob.cannula_segment(sc)
    pa, pb = ob.probe_segment(sc)
    cone = ob.in_cone(sc, Pf)
    retina = np.zeros(len(Pf), np.uint8)
    if sc.target.kind == "retinal":
        retina[np.linalg.norm(Pf - np.asarray(sc.target.xyz), axis=1) <= ob.lesion_radius_mm(sc)] = ob.TARGET
    flap = ob.target_flap(sc)
    if flap is not None:
        retina[flap.hit(L, Pf)[0] & cone] = ob.TARGET_SHADOW
    retina[(g.segment_segment_distance(L, Pf, a, b) <= g.CANNULA_RADIUS_MM) & cone] = ob.CANNULA_SHADOW
    cover = {
        ob.CANNULA: g.segment_segment_distance(C, Pf, a, b) <= g.CANNULA_RADIUS_MM,
        ob.BACKGROUND: g.segment_segment_distance(C, Pf, pa, pb) <= ob.LIGHT_PROBE_RADIUS_MM,
        ob.TARGET: flap.hit(C, Pf)[0] if flap is not None else np.zeros(len(Pf), bool),
    }
    return fov, retina, cover


@pytest.mark.parametrize("k", range(10))
def test_labels_equal_brute_force(renderer, k):
    sc = _scenes(192, 10, seed=SEED + 7)[k]
    f = renderer.render(sc, episode_rng(0, k))
    fov, retina, cover = _brute_labels(sc)
    got = f.mask.reshape(-1)
    assert not got[~fov].any(), "labels outside the field of view"
    got = got[fov]
    any_obj = cover[ob.CANNULA] | cover[ob.BACKGROUND] | cover[ob.TARGET]
    # where no object stands in front, the retina classes are exact
    assert np.array_equal(got[~any_obj], retina[~any_obj])
    # where exactly one object covers the pixel, its class wins over anything on the retina
    for cls, m in cover.items():
        only = m & (any_obj.astype(int) == m.astype(int)) & (np.sum([v for v in cover.values()], axis=0) == 1)
        assert np.all(got[only] == cls)
    # where several overlap, the label is one of theirs
    multi = np.sum([v for v in cover.values()], axis=0) > 1
    allowed = np.stack([np.where(m, c, 255) for c, m in cover.items()], 1)
    assert np.all((allowed[multi] == got[multi][:, None]).any(axis=1))


def _scene(kind="floating", light=(0.0, 0.0, 4.0), target=(0.3, 0.2, -9.0), tip=(-1.0, 0.0, -8.0), size=256):
    cam = g.Camera.fitting(size)
    rcm = np.array([-12 * np.cos(np.radians(30)), 0.0, 12 * np.sin(np.radians(30))])
    L = np.asarray(light, float)
    lp = LightProbe(tuple(L), (0.0, 12 * np.cos(np.radians(30)), 6.0), tuple(np.array([0, 0, -1.0])), 70.0)
    return Scene(cam, lp, tuple(rcm), g.pose_from_tip(rcm, np.asarray(tip, float)), Target(tuple(target), kind),
                 texture_seed=3).validated()


def test_occlusion_order(renderer):
    # light straight above: the cannula's shadow lies partly right under the cannula in the image,
    # and the flap hides part of its own shadow
    sc = _scene()
    f = renderer.render(sc, np.random.default_rng(0))
    fov, retina, cover = _brute_labels(sc)
    got = f.mask.reshape(-1)[fov]
    under = (retina == ob.CANNULA_SHADOW) & cover[ob.CANNULA] & ~cover[ob.BACKGROUND]
    assert under.sum() > 50 and np.all(got[under] == ob.CANNULA)
    hidden_ts = (retina == ob.TARGET_SHADOW) & cover[ob.TARGET] & ~cover[ob.CANNULA] & ~cover[ob.BACKGROUND]
    assert hidden_ts.sum() > 5 and np.all(got[hidden_ts] == ob.TARGET)
    # a shadow keypoint right under the cannula is not visible
    sc2 = _scene(tip=(0.0, 0.0, -10.0))
    assert not keypoints(sc2)["cannula_shadow_tip"].visible


def test_target_hidden_behind_cannula():
    # put the tip right between the camera and a retinal target
    t = np.array([0.5, 0.5, float(g.retina_z(0.5, 0.5))])
    sc = _scene(kind="retinal", target=tuple(t), tip=(0.5, 0.5, -9.0), light=(1.0, 5.5, -1.0))
    kp = keypoints(sc)
    assert not kp["target"].visible and not kp["target_shadow"].visible


def test_outside_fov_is_black(renderer):
    sc = _scenes(256, 1)[0]
    f = renderer.render(sc, np.random.default_rng(1))
    fov, _, _ = _brute_labels(sc)
    img = f.image.reshape(-1, 3)
    assert not img[~fov].any()
    assert img[fov].mean() > 40  # the retina is lit


def test_determinism(renderer):
    sc = _scenes(256, 3)[2]
    f1 = renderer.render(sc, episode_rng(5, 5))
    f2 = Renderer(RenderConfig()).render(sc, episode_rng(5, 5))
    assert f1.image.tobytes() == f2.image.tobytes() and f1.mask.tobytes() == f2.mask.tobytes()
    f3 = renderer.render(sc, episode_rng(5, 6))
    assert f3.mask.tobytes() == f1.mask.tobytes() and f3.image.tobytes() != f1.image.tobytes()


def test_size_1024_works(renderer):
    sc = _scenes(1024, 1, seed=3)[0]
    f = renderer.render(sc, np.random.default_rng(0))
    assert f.image.shape == (1024, 1024, 3) and f.image.dtype == np.uint8
    assert f.mask.shape == (1024, 1024) and f.mask.dtype == np.uint8
    kp = f.keypoints["cannula_shadow_tip"]
    if kp.visible:
        c, r = np.round(kp.xy).astype(int)
        assert f.mask[r, c] == ob.CANNULA_SHADOW
    assert (f.mask == ob.CANNULA).sum() > 1000


def test_frame_fields(renderer):
    sc = _scenes(128, 1)[0]
    f = renderer.render(sc, np.random.default_rng(0))
    assert f.scene is sc and f.image.shape == (128, 128, 3) and set(f.keypoints) == set(KEYPOINT_NAMES)
    assert f.mask.max() < len(CLASS_NAMES)


# ------------------------------------------------------------------ bad input (issue 2 item 8)


def test_image_size_below_64_fails_at_build():
    with pytest.raises(RenderError, match=r"render\.image_size.*≥ 64"):
        Renderer(RenderConfig(image_size=32))


def test_image_size_not_integer_fails_at_build():
    with pytest.raises(RenderError, match=r"render\.image_size.*integer"):
        Renderer(RenderConfig(image_size=100.5))
    with pytest.raises(RenderError, match=r"render\.image_size"):
        Renderer({"image_size": "512"})


def test_texture_missing_fails_at_build(tmp_path):
    with pytest.raises(RenderError, match=r"render\.texture_path.*existing image file"):
        Renderer(RenderConfig(texture_path=str(tmp_path / "nope.png")))


def test_texture_not_an_image_fails_at_build(tmp_path):
    p = tmp_path / "fundus.png"
    p.write_text("not an image")
    with pytest.raises(RenderError, match=r"render\.texture_path.*readable image"):
        Renderer(RenderConfig(texture_path=str(p)))


def test_unknown_render_key_fails():
    with pytest.raises(RenderError, match="shadow_strenght"):
        render_config_from({"shadow_strenght": 0.5})
    with pytest.raises(RenderError, match=r"render\.noise_sigma"):
        render_config_from({"noise_sigma": -1})


def test_scene_of_other_size_is_refused():
    r = Renderer(RenderConfig(image_size=256))
    sc = _scenes(128, 1)[0]
    with pytest.raises(RenderError, match="image_size"):
        r.render(sc, np.random.default_rng(0))


def test_user_fundus_photo(tmp_path):
    import cv2

    photo = np.zeros((300, 400, 3), np.uint8)
    cv2.circle(photo, (200, 150), 140, (40, 90, 200), -1)  # BGR: an orange disk
    cv2.circle(photo, (260, 150), 20, (170, 220, 250), -1)
    p = tmp_path / "photo.jpg"
    cv2.imwrite(str(p), photo)
    r = Renderer(RenderConfig(texture_path=str(p)))
    sc = _scenes(128, 1)[0]
    f = r.render(sc, np.random.default_rng(0))
    centre = f.image[54:74, 54:74].reshape(-1, 3).mean(0)
    assert centre[0] > centre[2]  # red over blue: the photo's colours came through
