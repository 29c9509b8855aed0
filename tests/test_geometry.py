"""Property and unit tests of eyels.geometry (hypothesis)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from eyels import geometry as g

R = g.EYE_RADIUS_MM
CAM = g.Camera.fitting(512)

coord = st.floats(-1.0, 1.0, allow_nan=False)


@st.composite
def inside_point(draw, max_norm: float = R - 0.3):
    """A point strictly inside the eye."""
    v = np.array([draw(coord), draw(coord), draw(coord)])
    assume(np.linalg.norm(v) > 1e-3)
    frac = draw(st.floats(0.0, 1.0))
    return v / np.linalg.norm(v) * frac * max_norm


@st.composite
def light_and_point(draw):
    L = draw(inside_point(max_norm=R - 1.0))
    P = draw(inside_point(max_norm=R - 0.2))
    assume(np.linalg.norm(P - L) > 0.05)
    return L, P


@given(light_and_point())
@settings(max_examples=200, deadline=None)
def test_shadow_on_sphere_and_on_ray_beyond_point(lp):
    L, P = lp
    S = g.shadow_point(L, P)
    assert abs(np.linalg.norm(S) - R) < 1e-9
    d, e = P - L, S - L
    # collinear with L→P and beyond P (t ≥ 1)
    assert np.linalg.norm(np.cross(d, e)) <= 1e-9 * max(1.0, np.linalg.norm(d) * np.linalg.norm(e))
    t = float(e @ d / (d @ d))
    assert t >= 1.0 - 1e-12


def test_shadow_of_known_point():
    # light at the centre: the shadow is the radial projection onto the sphere
    S = g.shadow_point(np.zeros(3), np.array([0.0, 0.0, -5.0]))
    np.testing.assert_allclose(S, [0, 0, -R], atol=1e-12)


@given(st.floats(0, 511), st.floats(0, 511), st.floats(-11.0, 8.0))
@settings(max_examples=200, deadline=None)
def test_projection_back_projection_round_trip(col, row, z):
    o, d = g.back_project(CAM, np.array([col, row]))
    # walk along the ray to height z and project again
    t = (z - o[2]) / d[2]
    p = o + t * d
    np.testing.assert_allclose(g.project(CAM, p), [col, row], atol=1e-8)


def test_principal_point_and_axes():
    c = (CAM.size - 1) / 2
    np.testing.assert_allclose(g.project(CAM, np.array([0.0, 0.0, -12.0])), [c, c])
    right = g.project(CAM, np.array([1.0, 0.0, -12.0]))
    up = g.project(CAM, np.array([0.0, 1.0, -12.0]))
    assert right[0] > c and abs(right[1] - c) < 1e-9  # column grows with +x
    assert up[1] < c and abs(up[0] - c) < 1e-9  # row grows with -y


def test_visible_disk_fills_95_percent():
    r = g.fov_radius_px(CAM)
    assert abs(2 * r / CAM.size - 0.95) < 1e-9
    rim = np.array([6.0, 0.0, -math.sqrt(R * R - 36.0)])
    assert abs(g.project(CAM, rim)[0] - CAM.center - r) < 1e-9


@given(st.floats(0.5, 20.0), st.floats(-180, 180), st.floats(-30, 85))
@settings(max_examples=200, deadline=None)
def test_pose_tip_round_trip_and_rcm_fixed(r, az, polar):
    rcm = np.array([-10.392304845413264, 0.0, 6.0])
    pose = g.Pose(r, az, polar)
    tip = g.tip_position(rcm, pose)
    back = g.pose_from_tip(rcm, tip)
    np.testing.assert_allclose(g.tip_position(rcm, back), tip, atol=1e-9)
    assert abs(back.r_mm - r) < 1e-9 and abs(back.polar_deg - polar) < 1e-7
    # every step motion keeps the trocar: the shaft line still passes through the rcm
    moved = g.step_pose(pose, 0.067, 0.5, -0.5)
    tip2 = g.tip_position(rcm, moved)
    assert abs(np.linalg.norm(tip2 - rcm) - (r + 0.067)) < 1e-9


def test_step_motions_directions():
    rcm = np.array([-10.39, 0.0, 6.0])
    pose = g.Pose(10.0, 0.0, 45.0)
    tip = g.tip_position(rcm, pose)
    down = g.tip_position(rcm, g.step_pose(pose, d_polar_deg=0.5))
    assert down[2] < tip[2]  # ΔV down lowers the tip
    inward = g.tip_position(rcm, g.step_pose(pose, d_r_mm=0.067))
    np.testing.assert_allclose(np.linalg.norm(inward - tip), 0.067, atol=1e-12)
    left = g.tip_position(rcm, g.step_pose(pose, d_azimuth_deg=0.5))
    assert left[1] > tip[1] and abs(left[2] - tip[2]) < 1e-12  # ΔH keeps the depth


def test_retina_z_and_clearance():
    assert g.retina_z(0.0, 0.0) == -R
    assert abs(g.tip_clearance(np.array([3.0, 4.0, -10.0])) - (-10.0 + math.sqrt(144 - 25))) < 1e-12
    assert g.tip_clearance(np.array([0.0, 0.0, -R])) == 0.0


def test_shaft_clearance_is_the_tip_for_a_descending_shaft():
    rcm = np.array([-10.392304845413264, 0.0, 6.0])
    tip = np.array([0.0, 0.0, -11.0])
    assert abs(g.shaft_clearance(rcm, tip) - (1.0 - g.CANNULA_RADIUS_MM)) < 1e-9
    # a tip on the retina gives a negative surface clearance (the shaft's surface is inside the retina)
    assert g.shaft_clearance(rcm, np.array([0.0, 0.0, -R])) < 0


def test_visible_range():
    assert g.in_visible_range(np.array([3.0, 3.0, -11.0]))
    assert not g.in_visible_range(np.array([5.0, 4.0, -10.0]))


@given(inside_point(max_norm=R - 0.5), inside_point(max_norm=R - 0.5))
@settings(max_examples=100, deadline=None)
def test_segment_distance_matches_brute_force(p, q):
    a, b = np.array([-10.0, 0.0, 6.0]), np.array([0.0, 0.0, -8.0])
    s = np.linspace(0, 1, 401)
    brute = np.min(np.linalg.norm((p + s[:, None] * (q - p))[:, None, :] - (a + s[:, None] * (b - a))[None], axis=-1))
    assert g.segment_segment_distance(p, q, a, b) <= brute + 1e-9
    assert g.segment_segment_distance(p, q, a, b) >= brute - 0.05


def test_line_helpers():
    x = g.intersect_lines_2d(np.array([0.0, 0.0]), np.array([1.0, 1.0]), np.array([2.0, 0.0]), np.array([0.0, 1.0]))
    np.testing.assert_allclose(x, [2.0, 2.0])
    assert g.intersect_lines_2d(np.zeros(2), np.array([1.0, 0]), np.ones(2), np.array([2.0, 0])) is None
    assert abs(g.point_line_distance_2d(np.array([0.0, 3.0]), np.zeros(2), np.array([5.0, 0.0])) - 3.0) < 1e-12


LIGHT = np.array([1.0, 5.5, -1.0])


@st.composite
def vitreous_point(draw):
    """A point in the lower eye, below the light, above the retina, inside the visible range."""
    x, y = draw(st.floats(-5.9, 5.9)), draw(st.floats(-5.9, 5.9))
    assume(x * x + y * y <= 36.0)
    z = draw(st.floats(float(g.retina_z(x, y)) + 1e-3, LIGHT[2] - 0.5))
    return np.array([x, y, z])


@given(vitreous_point())
@settings(max_examples=300, deadline=None)
def test_triangulation_inverts_projection_and_shadow(P):
    S = g.shadow_point(LIGHT, P)
    tri = g.triangulate(CAM, g.project(CAM, P), g.project(CAM, S), LIGHT)
    if tri.well_conditioned:
        assert np.linalg.norm(tri.point - P) < 1e-6
    else:
        # it says so where it is not: the light ray runs nearly along the camera ray
        assert tri.sin_angle < 0.02


def test_triangulation_is_mostly_well_conditioned_below_an_off_axis_light():
    rng = np.random.default_rng(0)
    ok = 0
    for _ in range(200):
        x, y = rng.uniform(-4, 4, 2)
        z = rng.uniform(float(g.retina_z(x, y)) + 0.05, -4.0)
        P = np.array([x, y, z])
        tri = g.triangulate(CAM, g.project(CAM, P), g.project(CAM, g.shadow_point(LIGHT, P)), LIGHT)
        ok += tri.well_conditioned
    assert ok > 190


def test_triangulation_flags_degenerate_geometry():
    # a point straight below a light on the optical axis: light ray ∥ camera ray
    L = np.array([0.0, 0.0, 0.0])
    P = np.array([0.0, 0.0, -6.0])
    S = g.shadow_point(L, P)
    tri = g.triangulate(CAM, g.project(CAM, P), g.project(CAM, S), L)
    assert not tri.well_conditioned


def test_triangulation_retinal_point_is_its_own_shadow():
    P = np.array([1.0, -2.0, float(g.retina_z(1.0, -2.0))])
    px = g.project(CAM, P)
    tri = g.triangulate(CAM, px, px, LIGHT)
    assert tri.well_conditioned and np.linalg.norm(tri.point - P) < 1e-6


def test_px_scale_and_angle_conversion():
    assert g.px_scale(512) == 0.5 and g.px_scale(1024) == 1.0
    assert abs(g.deg(g.rad(37.0)) - 37.0) < 1e-12
    np.testing.assert_allclose(g.rad(np.array([180.0])), [math.pi])


@pytest.mark.parametrize("size", [64, 512, 1024])
def test_camera_fitting_any_size(size):
    cam = g.Camera.fitting(size)
    assert cam.center == (size - 1) / 2
    assert abs(g.fov_radius_px(cam) - 0.95 * size / 2) < 1e-9


def test_unit_2d():
    u = g.unit_2d([3.0, -4.0])
    assert np.allclose(u, [0.6, -0.8])
    assert g.unit_2d(np.zeros(2)) is None
    assert g.unit_2d([1e-12, 0.0]) is None


def test_light_ray_gain_is_the_tip_shadow_gap_per_mm_of_height():
    cam = g.Camera.fitting(512)
    t = np.array([0.5, -1.0, g.retina_z(0.5, -1.0)])
    cam_centre = np.array([0.0, 0.0, cam.z_mm])
    on_view_ray = t + 0.08 * (cam_centre - t)  # a light on the camera ray through the target: the gap never opens
    assert g.light_ray_gain(cam, t, on_view_ray) < 1e-9
    light = t + np.array([3.0, 4.0, 10.0])
    k = g.light_ray_gain(cam, t, light)
    # a tip 0.5 mm up the light ray casts its shadow on the target: the gap is its image distance to the target
    tip = t + 0.5 * (light - t) / 10.0
    np.testing.assert_allclose(g.shadow_point(light, tip), t, atol=1e-9)
    assert k == pytest.approx(float(np.linalg.norm(g.project(cam, tip) - g.project(cam, t))) / 0.5)
    assert g.light_ray_gain(cam, t, t + [6.0, 8.0, 10.0]) > 1.9 * k  # twice the slant, about twice the gain
    with pytest.raises(ValueError, match="light above the target"):
        g.light_ray_gain(cam, t, t - [0.0, 0.0, 1.0])
