"""Masks → tips: analytic capsules, robustness (spurious blobs, missing masks, cut tips), GT masks of
rendered frames → keypoints within 1 px."""

from __future__ import annotations

import math
from dataclasses import replace

import cv2
import numpy as np
import pytest

from eyels.perception.features import extract_features, observation_from_features, shadow_behind_cover
from eyels.perception.lines import FeatureConfig, _line_from_stub, _shaft_line, axis_from_trocar, extract_line
from eyels.perception.masks import (CANNULA, CANNULA_SHADOW, TARGET, TARGET_SHADOW, boundary_points,
                                    claim_for_cannula_shadow, claim_stray_cannula, fit_circle, largest_component,
                                    target_shadow_region)
from eyels.contracts import HandMarks, ShadowQuality


def capsule(size: int, tip, angle_deg: float, hw: float, length: float) -> np.ndarray:
    """Boolean mask of a band of half-width ``hw`` ending in a half disc centred on ``tip`` (pixel centres)."""
    yy, xx = np.mgrid[0:size, 0:size].astype(float)
    d = np.array([math.cos(math.radians(angle_deg)), math.sin(math.radians(angle_deg))])
    du = (xx - tip[0]) * d[0] + (yy - tip[1]) * d[1]
    dv = -(xx - tip[0]) * d[1] + (yy - tip[1]) * d[0]
    t = np.clip(du, -length, 0.0)
    return (du - t) ** 2 + dv**2 <= hw * hw


def _trocar(tip, angle_deg, dist=400.0):
    d = np.array([math.cos(math.radians(angle_deg)), math.sin(math.radians(angle_deg))])
    return np.asarray(tip) - dist * d


@pytest.mark.parametrize("seed", range(6))
def test_capsule_tip_subpixel(seed):
    rng = np.random.default_rng(seed)
    tip = rng.uniform(180, 330, 2)
    ang = rng.uniform(0, 360)
    hw = rng.uniform(9, 16)
    m = capsule(512, tip, ang, hw, 220)
    f = extract_line(m, _trocar(tip, ang))
    assert f is not None
    assert np.linalg.norm(f.tip - tip) < 0.5
    d = np.array([math.cos(math.radians(ang)), math.sin(math.radians(ang))])
    assert f.direction @ d > math.cos(math.radians(1.0))  # points to the tip, within 1°
    assert abs(f.half_width - hw) < 0.6


def test_orientation_follows_trocar():
    tip = np.array([300.0, 256.0])
    m = capsule(512, tip, 0.0, 12, 150)
    f = extract_line(m, np.array([-50.0, 256.0]))
    back = extract_line(m, np.array([600.0, 256.0]))  # trocar on the other side: the other end is the tip
    assert np.linalg.norm(f.tip - tip) < 0.5
    assert back is not None and np.linalg.norm(back.tip - (tip - [150, 0])) < 0.5


def test_spurious_blobs_are_ignored():
    tip = np.array([260.0, 240.0])
    m = capsule(512, tip, 20.0, 12, 200)
    m[400:410, 400:412] = True  # a small false blob
    m[30:36, 200:240] = True
    f = extract_line(m, _trocar(tip, 20.0))
    assert f is not None and np.linalg.norm(f.tip - tip) < 0.5


def test_missing_or_tiny_mask_is_not_visible():
    assert extract_line(np.zeros((512, 512), bool), np.array([0.0, 0.0])) is None
    m = np.zeros((512, 512), bool)
    m[100:104, 100:104] = True
    assert extract_line(m, np.array([0.0, 0.0])) is None
    labels = np.zeros((512, 512), np.uint8)
    f = extract_features(labels, np.array([0.0, 256.0]))
    assert f.tip is None and f.shadow is None and f.target is None and f.target_shadow is None


def test_tip_cut_by_frame_or_fov_is_not_visible():
    tip = np.array([520.0, 256.0])  # beyond the right edge: the mask ends at the frame
    m = capsule(512, tip, 0.0, 12, 300)
    assert extract_line(m, np.array([-100.0, 256.0])) is None
    tip = np.array([300.0, 256.0])
    m = capsule(512, tip, 0.0, 12, 200)
    fov = (255.5, 255.5, 50.0)  # the cap's front lies outside this field of view
    m &= np.hypot(*(np.mgrid[0:512, 0:512][::-1] - 255.5)) < 50
    assert extract_line(m, np.array([-100.0, 256.0]), fov=fov) is None


@pytest.mark.parametrize("ang", [20.0, 160.0, 250.0])
def test_a_stub_cut_by_the_rim_behind_its_cap(ang):
    # a shadow entering the view: only its cap and a short piece of band lie inside the field of view
    fov = (255.5, 255.5, 240.0)
    d = np.array([math.cos(math.radians(ang)), math.sin(math.radians(ang))])
    rim_pt = np.array([fov[0], fov[1]]) - fov[2] * d  # where the object enters, from the side opposite to d
    hw = 14.0
    tip = rim_pt + (hw + 4.0) * d  # the cap's centre hw + 4 px inside the rim
    yy, xx = np.mgrid[0:512, 0:512]
    m = capsule(512, tip, ang, hw, 300) & (np.hypot(xx - fov[0], yy - fov[1]) < fov[2])
    trocar = _trocar(tip, ang)
    assert extract_line(m, trocar, fov=fov) is None  # the library default: no band, no tip
    f = extract_line(m, trocar, fov=fov, cfg=FeatureConfig(rim_stubs=True))
    assert f is not None and np.linalg.norm(f.tip - tip) < 1.5
    assert f.direction @ d > math.cos(math.radians(15.0))
    assert abs(f.half_width - hw) < 1.5
    # a long band cut by the rim is no stub: its verdict (here: seen, by the band fit) is unchanged
    long = capsule(512, np.array([256.0, 256.0]), ang, hw, 300) & (np.hypot(xx - fov[0], yy - fov[1]) < fov[2])
    a = extract_line(long, _trocar(np.array([256.0, 256.0]), ang), fov=fov)
    b = extract_line(long, _trocar(np.array([256.0, 256.0]), ang), fov=fov, cfg=FeatureConfig(rim_stubs=True))
    assert a is not None and b is not None and np.allclose(a.tip, b.tip)
    # the stub fit answers only for components at the rim
    blob = np.hypot(xx - 256.0, yy - 256.0) < hw
    assert _line_from_stub(blob, *np.nonzero(blob), None, fov, FeatureConfig(rim_stubs=True), 0.5) is None
    assert _line_from_stub(m, *np.nonzero(m), None, fov, FeatureConfig(rim_stubs=True), 0.5) is not None


def _fixture_cases(name: str, image_key: str) -> list:
    """(image path, case) of each case in ``tests/fixtures/<name>``, a JSON file with a ``cases`` list."""
    import json
    from pathlib import Path
    here = Path(__file__).parent / "fixtures"
    meta = json.loads((here / name).read_text())
    return [(here / c[image_key], c) for c in meta["cases"]]


@pytest.mark.parametrize("path,case", _fixture_cases("truth_shadow_stubs.json", "labels"), ids=lambda x: getattr(x, "stem", ""))
def test_a_shadow_stub_is_centred_by_the_ellipse_of_its_cap(path, case):
    """The renderer's exact labels where the cannula shadow enters the view as a rim stub (benchmark 55, 441,
    453: retinal targets 20–35 px inside the rim at 512). The circle through the stub's cap puts the tip 2.6 px
    behind the exact one; ``stub_ellipse`` centres it by the ellipse of its cap's front half, as the band fit does."""
    lab = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    gt = np.array(case["gt_shadow_tip"])

    def shadow(**kw):
        f = extract_features(lab, np.array(case["trocar"]), fov=tuple(case["fov"]), blobs=False,
                             cfg=FeatureConfig(rim_stubs=True, light_line=True, **kw),
                             light_tip=np.array(case["light_tip"]))
        assert f.shadow is not None and f.shadow.stub and f.shadow.stub_kind == "rim"
        return f.shadow

    assert np.linalg.norm(shadow().tip - gt) > 2.0
    assert np.linalg.norm(shadow(stub_ellipse=True).tip - gt) < 0.5
    assert np.allclose(shadow(stub_ellipse=True, shadow_ellipse=False).tip, shadow(shadow_ellipse=False).tip)


def test_shadow_direction_from_its_edges_where_the_rim_cuts_the_band_obliquely():
    """A shadow band entering the view at 40° to the rim's normal: the PCA of its pixels tilts (the rim cuts one
    edge shorter), the two-edge fit does not."""
    fov = (255.5, 255.5, 240.0)
    yy, xx = np.mgrid[0:512, 0:512]
    ang, hw = 40.0, 14.0
    d = np.array([math.cos(math.radians(ang)), math.sin(math.radians(ang))])
    tip = np.array([fov[0] - fov[2] + 40.0, fov[1]])
    m = capsule(512, tip, ang, hw, 300) & (np.hypot(xx - fov[0], yy - fov[1]) < fov[2])
    err = {}
    for edges in (False, True):
        f = extract_line(m, _trocar(tip, ang), elliptic_cap=True, fov=fov, cfg=FeatureConfig(shadow_dir_edges=edges))
        assert f is not None and np.linalg.norm(f.tip - tip) < 1.0
        err[edges] = math.degrees(math.acos(min(1.0, float(f.direction @ d))))
    assert err[True] < 1.0 < 5.0 < err[False], err


@pytest.mark.parametrize("ang, inset, light_deg", [(0.0, 1.0, 200.0), (40.0, 0.0, 220.0), (-30.0, 2.0, 160.0)])
def test_a_cap_cut_at_its_centre_by_the_rim_is_placed_on_the_light_line(ang, inset, light_deg):
    """The shadow's cap lies across the rim (its centre ``inset`` px inside): neither the band nor the stub fit
    places it; on the line from the light tip through the cannula tip it is found to within 1 px. A line that
    misses the shadow, or a cap centred beyond the rim, gives no tip."""
    fov = (255.5, 255.5, 240.0)
    yy, xx = np.mgrid[0:512, 0:512]
    inview = np.hypot(xx - fov[0], yy - fov[1]) < fov[2]
    w = np.array([math.cos(math.radians(light_deg)), math.sin(math.radians(light_deg))])
    cannula_deg = math.degrees(math.atan2(w[1], w[0])) + 30.0

    def scene(inset_px):
        """(labels, trocar, light tip, shadow tip): light tip, cannula tip and shadow tip on one line."""
        s = np.array([fov[0] - fov[2] + inset_px, fov[1]])
        t = s - 90.0 * w
        lab = np.zeros((512, 512), np.uint8)
        lab[capsule(512, s, ang, 14.0, 300) & inview] = CANNULA_SHADOW
        lab[capsule(512, t, cannula_deg, 7.0, 150)] = 1
        return lab, _trocar(t, cannula_deg), s - 400.0 * w, s

    lab, trocar, light, s = scene(inset)
    on = FeatureConfig(rim_stubs=True, light_line=True)
    assert extract_features(lab, trocar, fov=fov, cfg=FeatureConfig(rim_stubs=True), blobs=False,
                            light_tip=light).shadow is None
    f = extract_features(lab, trocar, fov=fov, cfg=on, blobs=False, light_tip=light)
    assert f.shadow is not None and f.shadow.stub and np.linalg.norm(f.shadow.tip - s) < 1.0
    assert f.shadow.stub_kind in ("light_line", "light_line_cap")
    assert extract_features(lab, trocar, fov=fov, cfg=on, blobs=False).shadow is None  # no light tip marked
    off_line = light + 60.0 * np.array([-w[1], w[0]])
    assert extract_features(lab, trocar, fov=fov, cfg=on, blobs=False, light_tip=off_line).shadow is None
    lab, trocar, light, _ = scene(-6.0)  # the cap's centre 6 px beyond the rim: not in view
    assert extract_features(lab, trocar, fov=fov, cfg=on, blobs=False, light_tip=light).shadow is None


@pytest.mark.parametrize("ang, rel, cover, fits_fail", [(0.0, 90.0, 10.0, True), (40.0, 120.0, 6.0, True),
                                                          (-30.0, 60.0, 14.0, False), (120.0, 100.0, 8.0, True),
                                                          (200.0, -90.0, 0.0, False)])
def test_a_cap_hidden_in_the_target_shadow_is_placed_on_the_light_line(ang, rel, cover, fits_fail):
    """The shadow's cap lies inside the target's shadow (labelled so: the two merge, dark on dark): with
    ``hidden_cap`` and the target shadow's region as ``cover`` its tip is where the band meets the line from
    the light tip through the cannula tip, within 1 px; the same when the segmenter calls the merged shadows
    all cannula shadow and only the region tells that their front is hidden. A band bitten off against
    background, no light tip marked, or a crossing under the cannula gives no hidden cap. Known limit (``fits_fail`` False): where the cap
    fits take the front against the target shadow for a partial cap, their wrong tip stands (taking the region's
    pixels out of the cap fits lost more paper × learned landings than it won)."""
    d = np.array([math.cos(math.radians(ang)), math.sin(math.radians(ang))])
    w = np.array([math.cos(math.radians(ang + rel)), math.sin(math.radians(ang + rel))])
    s = np.array([260.0, 250.0])
    t = s - 70.0 * w  # light tip → cannula tip → shadow tip on one line
    yy, xx = np.mgrid[0:512, 0:512]
    blob = np.hypot(xx - (s[0] + cover * d[0]), yy - (s[1] + cover * d[1])) < 22.0
    lab = np.zeros((512, 512), np.uint8)
    lab[capsule(512, s, ang, 14.0, 200)] = CANNULA_SHADOW
    lab[blob] = TARGET_SHADOW
    lab[capsule(512, t, ang, 7.0, 150)] = 1
    trocar, light, fov = _trocar(s, ang), s - 300.0 * w, (255.5, 255.5, 240.0)
    on = FeatureConfig(rim_stubs=True, light_line=True, hidden_cap=True)
    kw = dict(fov=fov, blobs=False, light_tip=light)
    f = extract_features(lab, trocar, cfg=on, cover=blob, **kw)
    if not fits_fail:  # a front against the target shadow that the cap fits take for a (wrong) cap: no fallback
        assert f.shadow is not None and not f.shadow.stub and np.linalg.norm(f.shadow.tip - s) > 5.0
    else:
        assert f.shadow is not None and f.shadow.stub and np.linalg.norm(f.shadow.tip - s) < 1.0
        assert extract_features(lab, trocar, cfg=replace(on, hidden_cap=False), cover=blob, **kw).shadow is None
    # the segmenter calls the merged shadows all cannula shadow, whose front is then the target shadow's outline
    # against background: the target shadow's region (taken earlier, dilated 2 px as LearnedPerception does)
    # says that front is hidden
    merged = (lab == CANNULA_SHADOW) | blob
    region = cv2.dilate(blob.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    g = shadow_behind_cover(merged, f.tip, light, trocar, region, fov, on)  # the fallback itself, in every case
    assert g is not None and g.stub and g.stub_kind == "hidden_cap" and np.linalg.norm(g.tip - s) < 1.0
    assert shadow_behind_cover(merged, f.tip, light, trocar, np.zeros_like(blob), fov, on) is None
    # never under the cannula: a shadow tip hidden there is the tip meeting its shadow (left to the guard)
    assert shadow_behind_cover(merged, f.tip, light, trocar, region, fov, on, cannula=region) is None
    bitten = extract_features(np.where(lab == TARGET_SHADOW, 0, lab), trocar, cfg=on, **kw).shadow
    assert bitten is None or not bitten.stub  # whatever the cap fits make of the bite, no hidden cap
    no_light = extract_features(lab, trocar, cfg=on, fov=fov, blobs=False, cover=blob).shadow
    assert no_light is None or not no_light.stub  # no light tip marked: no hidden cap


def test_occluded_edges_are_not_used():
    # shadow capsule whose cap is half covered by the cannula: edges against the occluder are skipped
    tip = np.array([250.0, 250.0])
    sh = capsule(512, tip, 0.0, 16, 200)
    occ = capsule(512, np.array([262.0, 300.0]), -90.0, 12, 300) & ~np.zeros_like(sh)
    occ &= np.abs(np.mgrid[0:512, 0:512][1] - 262.0) < 4  # a thin vertical bar over the cap's front
    vis = sh & ~occ
    f = extract_line(vis, _trocar(tip, 0.0), occluder=occ)
    assert f is not None and np.linalg.norm(f.tip - tip) < 1.0


def _disc(size, c, r):
    yy, xx = np.mgrid[0:size, 0:size].astype(float)
    return np.hypot(xx - c[0], yy - c[1]) <= r


def test_target_shadow_region_is_the_component_at_the_mark():
    lab = np.zeros((256, 256), np.uint8)
    lab[_disc(256, (100, 100), 8)] = TARGET_SHADOW
    lab[_disc(256, (200, 60), 5)] = TARGET_SHADOW
    reg = target_shadow_region(lab, (104, 112), 10.0)  # the mark just outside the blob, as the shadow of its centre
    assert reg is not None and reg[100, 100] and not reg[60, 200]
    assert target_shadow_region(lab, (150, 150), 10.0) is None
    assert target_shadow_region(np.zeros_like(lab), (100, 100), 10.0) is None


def test_the_cannula_shadows_cap_called_target_shadow_is_claimed_back():
    # the segmenter calls the cap of the cannula shadow target shadow where it runs into the target's shadow
    tip = np.array([300.0, 250.0])
    sh = capsule(512, tip, 0.0, 14, 220)
    static = _disc(512, (318.0, 268.0), 9)  # the target's shadow, taken before the cannula shadow came
    far = _disc(512, (100.0, 420.0), 7)  # another dark blob called target shadow, not touching the cannula shadow
    net = np.zeros((512, 512), np.uint8)
    net[sh] = CANNULA_SHADOW
    net[sh & (np.mgrid[0:512, 0:512][1] > 296)] = TARGET_SHADOW  # the cap's front
    net[static] = TARGET_SHADOW
    net[far] = TARGET_SHADOW
    trocar = _trocar(tip, 0.0)
    assert extract_features(net, trocar, blobs=False).shadow is None or \
        np.linalg.norm(extract_features(net, trocar, blobs=False).shadow.tip - tip) > 2.0
    fixed = claim_for_cannula_shadow(net, static)
    assert (fixed[static] == TARGET_SHADOW).all() and (fixed[far] == TARGET_SHADOW).all()
    assert (fixed[sh & ~static] == CANNULA_SHADOW).all()
    # the edges against the target's shadow are no shadow edges: the tip from the rest of the cap
    f = extract_features(fixed, trocar, blobs=False, shadow_occluder=static).shadow
    assert f is not None and np.linalg.norm(f.tip - tip) < 1.0
    assert claim_for_cannula_shadow(net, static | sh | far) is net  # nothing outside the region: unchanged


def _ring_frame():
    """A cannula, and its shadow running under a target whose dark ring (the shadow's cap) the net called cannula."""
    yy, xx = np.mgrid[0:512, 0:512]
    tip, sh_tip = np.array([220.0, 120.0]), np.array([330.0, 300.0])
    can, sh = capsule(512, tip, 0.0, 10, 300), capsule(512, sh_tip, 0.0, 14, 220)
    target = _disc(512, (318.0, 300.0), 8)
    net = np.zeros((512, 512), np.uint8)
    net[can] = CANNULA
    net[sh] = CANNULA_SHADOW
    net[sh & (xx > 300)] = CANNULA  # the ring around the target, and the cap
    net[target] = TARGET
    return net, sh_tip, target, _trocar(np.array([220.0, 210.0]), 0.0)


def test_a_stray_cannula_ring_on_the_shadow_is_claimed_for_the_shadow():
    net, sh_tip, target, trocar = _ring_frame()
    before = extract_features(net, trocar, blobs=False, shadow_occluder=target).shadow
    assert before is None or np.linalg.norm(before.tip - sh_tip) > 5.0
    fixed = claim_stray_cannula(net, 40.0)
    ring = (net == CANNULA) & (np.mgrid[0:512, 0:512][1] > 300)
    assert ring.any() and (fixed[ring] == CANNULA_SHADOW).all()
    assert (fixed[~ring] == net[~ring]).all()  # the cannula (and all else) stays
    f = extract_features(fixed, trocar, blobs=False, shadow_occluder=target)
    assert f.tip is not None and np.linalg.norm(f.tip.tip - np.array([220.0, 120.0])) < 1.0
    assert f.shadow is not None and np.linalg.norm(f.shadow.tip - sh_tip) < 1.0
    # the option in FeatureConfig does the same (the gap 40 px at 1024: 20 px at 512)
    g = extract_features(net, trocar, blobs=False, shadow_occluder=target, cfg=FeatureConfig(stray_cannula_px=40.0))
    assert g.shadow is not None and np.allclose(g.shadow.tip, f.shadow.tip)


def test_a_stray_cannula_piece_near_the_cannula_or_off_the_shadow_stays_cannula():
    net, _, _, _ = _ring_frame()
    assert claim_stray_cannula(net, 400.0) is net  # the ring lies closer than 400 px to the cannula
    lone = net.copy()
    lone[lone == CANNULA_SHADOW] = 0  # no shadow to touch
    assert claim_stray_cannula(lone, 40.0) is lone
    one = np.where(net == CANNULA_SHADOW, net, 0).astype(np.uint8)
    one[capsule(512, np.array([220.0, 120.0]), 0.0, 10, 300)] = CANNULA  # a single cannula component
    assert claim_stray_cannula(one, 40.0) is one
    with pytest.raises(ValueError, match="stray_cannula_px"):
        FeatureConfig(stray_cannula_px=-1.0).validate()


def _largest_component_full_frame(mask: np.ndarray) -> np.ndarray | None:
    """The whole-frame reference that ``largest_component`` (labelled in the bounding box) must equal."""
    n, lab, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
    return None if n <= 1 else lab == 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))


@pytest.mark.parametrize("seed", range(4))
def test_largest_component_equals_the_whole_frame_labelling(seed):
    rng = np.random.default_rng(seed)
    m = np.zeros((96, 128), bool)
    for _ in range(6):  # blobs of equal and unequal sizes: ties go to the first in raster order
        r, c, h, w = rng.integers(5, 80), rng.integers(5, 110), rng.integers(1, 9), rng.integers(1, 9)
        m[r:r + h, c:c + w] = True
    m[rng.random(m.shape) < 0.01] = True  # specks, some on the frame's border
    got = largest_component(m)
    np.testing.assert_array_equal(got, _largest_component_full_frame(m))
    assert largest_component(np.zeros((8, 8), bool)) is None
    assert largest_component(m, min_area=got.sum() + 1) is None


def test_fit_circle_and_boundary_points():
    t = np.linspace(0, np.pi, 50)
    pts = np.stack([10 + 7 * np.cos(t), -3 + 7 * np.sin(t)], 1)
    c, r, res = fit_circle(pts)
    assert np.allclose(c, [10, -3], atol=1e-6) and abs(r - 7) < 1e-6 and res < 1e-6
    m = np.zeros((5, 5), bool)
    m[1:4, 1:4] = True
    bp = boundary_points(m, ~m)
    assert len(bp) == 12 and np.all((bp >= 0.5) & (bp <= 3.5))


def test_feature_config_validation():
    with pytest.raises(ValueError, match="cap_half_angle_deg"):
        FeatureConfig(cap_half_angle_deg=5).validate()
    with pytest.raises(ValueError, match="min_line_area"):
        FeatureConfig(min_line_area=-1).validate()
    with pytest.raises(ValueError, match="light_line_min_deg"):
        FeatureConfig(light_line_min_deg=0.0).validate()
    with pytest.raises(ValueError, match="shaft_width_tol"):
        FeatureConfig(shaft_width_tol=0.0).validate()
    with pytest.raises(ValueError, match="shaft_cap_min_arc_deg"):
        FeatureConfig(shaft_cap_min_arc_deg=200.0).validate()
    with pytest.raises(ValueError, match="labels"):
        extract_features(np.zeros((4, 4, 3)), np.zeros(2))


def test_observation_uses_hand_marks_and_measured_tips():
    tip = np.array([260.0, 240.0])
    labels = capsule(512, tip, 10.0, 12, 200).astype(np.uint8)
    f = extract_features(labels, _trocar(tip, 10.0))
    marks = HandMarks(np.array([1.0, 2.0]), np.array([3.0, 4.0]), np.array([5.0, 6.0]), _trocar(tip, 10.0))
    obs = observation_from_features(f, marks, 512)
    assert obs.cannula_visible and not obs.shadow_visible
    assert np.linalg.norm(obs.tip - tip) < 0.5 and np.allclose(obs.target, [1, 2])
    assert obs.shadow_quality is None and not obs.shadow_stub and obs.shadow_gap_px is None  # no shadow tip: not said
    assert np.allclose(obs.light_tip, [5, 6]) and np.allclose(obs.trocar, marks.trocar) and obs.light_trocar is None
    gap = observation_from_features(f, marks, 512, shadow_gap_px=7.5)  # the learned perception's masks' gap
    assert gap.shadow_gap_px == 7.5 and "shadow_gap_px" not in gap.info


def test_a_stub_shadow_is_present_for_the_paper_and_absent_for_depth_controllers():
    from eyels.perception.features import Features, LineFeature
    from eyels.perception.observation import without_stub_shadow

    marks = HandMarks(np.array([1.0, 2.0]), np.array([3.0, 4.0]), np.array([5.0, 6.0]), np.array([-200.0, 256.0]))
    line = LineFeature(np.array([100.0, 200.0]), np.array([1.0, 0.0]), 12.0, 500, 0.3)
    stub = LineFeature(np.array([60.0, 300.0]), np.array([0.0, -1.0]), 20.0, 400, 0.4, stub_kind="rim")
    obs = observation_from_features(Features(line, stub, None, None), marks, 512)
    assert obs.shadow_visible and obs.shadow_stub and obs.shadow_quality is ShadowQuality.RIM
    bare = without_stub_shadow(obs)
    assert not bare.shadow_visible and bare.cannula_visible
    full = observation_from_features(Features(line, line, None, None), marks, 512)
    assert without_stub_shadow(full) is full and full.shadow_quality is ShadowQuality.FULL and not full.shadow_stub
    for kind in ("light_line", "light_line_cap", "hidden_cap"):  # every stub kind is typed, and a stub
        q = observation_from_features(Features(line, replace(stub, stub_kind=kind), None, None), marks, 512)
        assert q.shadow_quality is ShadowQuality(kind) and q.shadow_stub and not without_stub_shadow(q).shadow_visible


@pytest.fixture(scope="module")
def rendered():
    """GT masks and keypoints of rendered frames across an approach (two textures)."""
    from eyels.train.seg_data import frame_set

    return frame_set("render", 4242, 40, {}, {}, cache_dir=None, progress=False, frames_per_texture=20)


def test_gt_masks_to_keypoints_within_1px(rendered):
    fs = rendered
    tip_err, sh_err = [], []
    for k in range(len(fs)):
        kp = fs.keypoints[k]
        f = extract_features(fs.masks[k], kp[5, :2], fov=tuple(float(v) for v in fs.fov[k]))
        cx, cy, R = fs.fov[k]
        cap_inside = math.hypot(kp[0, 0] - cx, kp[0, 1] - cy) + 16 < R  # the whole cap is in view
        if kp[0, 2] > 0.5:
            assert f.tip is not None or not cap_inside, f"frame {k}: visible cannula tip not found"
            if f.tip is not None:
                tip_err.append(np.linalg.norm(f.tip.tip - kp[0, :2]))
        elif f.tip is not None:
            pytest.fail(f"frame {k}: a tip was reported where the ground truth says hidden")
        if kp[1, 2] > 0.5 and f.shadow is not None:
            sh_err.append(np.linalg.norm(f.shadow.tip - kp[1, :2]))
    tip_err, sh_err = np.array(tip_err), np.array(sh_err)
    assert len(tip_err) >= 30 and tip_err.max() < 1.0
    # the shadow's cap is a conic section of the light's cone, not a circle: its fitted centre is
    # sub-pixel on most frames but not all (measured on 300 frames: median 0.41 px, p95 1.3 px)
    assert len(sh_err) >= 10
    assert np.median(sh_err) < 0.7 and np.mean(sh_err < 1.0) >= 0.7 and sh_err.max() < 2.5, np.round(sh_err, 2)


@pytest.mark.parametrize("path,case", _fixture_cases("net_cannula_merged.json", "mask"), ids=lambda x: getattr(x, "stem", ""))
def test_a_cannula_tip_merged_with_its_shadow_is_found_on_the_shaft(path, case):
    # the shipped net's cannula masks where the tip meets its shadow: a lobe on the cap; the band's cap fit
    # gives no tip (a hold in the closed loop) or one several px off with a radius too large; the shaft's centre
    # line and width place it
    m = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE) > 0
    trocar, fov, gt = np.array(case["trocar"]), tuple(case["fov"]), np.array(case["gt_tip"])
    f0 = extract_line(m, trocar, fov=fov, scale=0.5)
    assert f0 is None or np.linalg.norm(f0.tip - gt) > 3.0
    f = extract_line(m, trocar, fov=fov, scale=0.5, cfg=FeatureConfig(shaft_cap_fit=True))
    assert f is not None and np.linalg.norm(f.tip - gt) < 2.0


@pytest.mark.parametrize("ang", [0.0, 160.0, 250.0])
def test_the_shaft_fit_leaves_a_clean_cap_alone_and_ignores_a_lobe(ang):
    tip, hw = np.array([300.0, 260.0]), 13.0
    m = capsule(512, tip, ang, hw, 250)
    on = FeatureConfig(shaft_cap_fit=True)
    clean = extract_line(m, _trocar(tip, ang), cfg=on)
    assert clean is not None and np.array_equal(clean.tip, extract_line(m, _trocar(tip, ang)).tip)
    a = math.radians(ang + 80.0)  # a lobe on the cap's side (the shadow's edge, merged)
    c = tip + hw * np.array([math.cos(a), math.sin(a)])
    yy, xx = np.mgrid[0:512, 0:512]
    m |= np.hypot(xx - c[0], yy - c[1]) <= 0.8 * hw
    assert np.linalg.norm(extract_line(m, _trocar(tip, ang)).tip - tip) > 5.0  # the plain cap fit takes the lobe
    f = extract_line(m, _trocar(tip, ang), cfg=on)
    assert f is not None and np.linalg.norm(f.tip - tip) < 1.0 and abs(f.half_width - hw) < 0.6


def test_cannula_neck_is_trimmed_from_the_cap():
    tip, ang, hw = np.array([300.0, 250.0]), 15.0, 13.0
    clean = capsule(512, tip, ang, hw, 220)
    d = np.array([math.cos(math.radians(ang)), math.sin(math.radians(ang))])
    n = np.array([-d[1], d[0]])
    neck = capsule(512, tip + 24.0 * d + 6.0 * n, ang, 3.0, 24.0)  # a thin neck from the cap's side, 11 px past its front
    m = clean | neck
    trocar = _trocar(tip, ang)
    off = extract_line(m, trocar)
    assert off is None or np.linalg.norm(off.tip - tip) > 10.0  # the neck spoils the cap: no tip, or one on the neck
    f = extract_line(m, trocar, neck_frac=0.5)  # the neck's base by the cap's side stays: a tip within a few px
    assert f is not None and np.linalg.norm(f.tip - tip) < 3.0
    g0, g1 = extract_line(clean, trocar), extract_line(clean, trocar, neck_frac=0.5)  # no neck: nothing changes
    np.testing.assert_allclose(g1.tip, g0.tip, atol=1e-9)
    labels = np.where(m, 1, 0)  # extract_features trims the cannula with cfg.cannula_neck_frac
    on = extract_features(labels, trocar, cfg=FeatureConfig(cannula_neck_frac=0.5), blobs=False)
    np.testing.assert_allclose(on.tip.tip, f.tip, atol=1e-9)
    with pytest.raises(ValueError, match="cannula_neck_frac"):
        FeatureConfig(cannula_neck_frac=1.5).validate()


def test_gt_masks_within_1px_with_the_neck_trim(rendered):
    fs, cfg = rendered, FeatureConfig(cannula_neck_frac=0.5)
    err = [np.linalg.norm(f.tip.tip - fs.keypoints[k][0, :2]) for k in range(len(fs))
           if fs.keypoints[k][0, 2] > 0.5
           and (f := extract_features(fs.masks[k], fs.keypoints[k][5, :2], fov=tuple(float(v) for v in fs.fov[k]),
                                      cfg=cfg)).tip is not None]
    assert len(err) >= 30 and max(err) < 1.0


@pytest.mark.parametrize("ang", [10.0, 135.0, 250.0])
def test_a_cannula_cut_by_the_light_probe_is_not_continued_past_the_probe(ang):
    """The light probe across the shaft: the tip is never placed past the probe (the option that looked for it there,
    occluded_tip_px, was measured and removed: docs/RESULTS.md, 2026-12-24 #4)."""
    tip, hw, gap = np.array([300.0, 256.0]), 12.0, 22.0
    d = np.array([math.cos(math.radians(ang)), math.sin(math.radians(ang))])
    m = capsule(512, tip, ang, hw, 260)
    yy, xx = np.mgrid[0:512, 0:512]
    s = (xx - tip[0]) * d[0] + (yy - tip[1]) * d[1]
    probe = (s > -2.0 * hw - gap) & (s < -2.0 * hw)  # a band across the shaft, 2 half-widths behind the tip
    trocar = _trocar(tip, ang)
    cut = extract_features(np.where(m & ~probe, CANNULA, 0), trocar, blobs=False)
    assert cut.tip is None or np.linalg.norm(cut.tip.tip - tip) > 20.0  # the tip placed at the probe's edge, or none
    whole = extract_features(np.where(m, CANNULA, 0), trocar, blobs=False)  # uncut: the tip itself
    assert whole.tip is not None and np.linalg.norm(whole.tip.tip - tip) < 1.0
    with pytest.raises(TypeError, match="occluded_tip_px"):
        FeatureConfig(occluded_tip_px=80.0)


@pytest.mark.parametrize("ang", [0.0, 12.0, 26.565, 44.6, 45.0, 135.0, 243.435, 315.0])
@pytest.mark.parametrize("hw", [6.5, 12.0])
def test_the_shaft_half_width_along_pixel_diagonals(ang, hw):
    # (half the median slice's pixel count was 8.5 for 12 at 45°: the slices hold one or two pixel diagonals)
    tip = np.array([300.3, 256.2])
    rows, cols = np.nonzero(capsule(512, tip, ang, hw, 260))
    xy = np.stack([cols, rows], 1).astype(float)
    shaft = _shaft_line(xy, axis_from_trocar(xy, _trocar(tip, ang)))
    assert shaft is not None and abs(shaft[2] - hw) < 0.4
    d = np.array([math.cos(math.radians(ang)), math.sin(math.radians(ang))])
    assert shaft[1] @ d > math.cos(math.radians(0.5))
