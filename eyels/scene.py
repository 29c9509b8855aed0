"""Scene dataclasses and seeded samplers: the eye, camera, light probe, cannula and target.

A :class:`Scene` is everything needed to render one frame or start one episode. Samplers take a
``numpy.random.Generator`` and a :class:`SceneConfig`; nothing here draws from global state.
Random targets follow the paper's Table II. All lengths mm, angles degrees (docs/ARCHITECTURE.md, Frames).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields, replace
from typing import Literal

import numpy as np

from eyels import geometry as g
from eyels.config_keys import check_ranges, num

TargetKind = Literal["floating", "retinal"]

#: Paper Table II: per-axis mean and *variance* (mm, mm²) of the generated targets.
TABLE_II = {
    "floating": {"percent": 46.78, "mean": (0.60, -1.00, -9.02), "var": (3.00, 4.71, 1.98)},
    "retinal": {"percent": 53.22, "mean": (-0.02, 0.06, -11.48), "var": (5.03, 7.08, 0.08)},
}
#: The fixed seed of the 1926-target benchmark set: never change it, so every result compares.
BENCHMARK_SEED = 1926
BENCHMARK_SIZE = 1926


class SceneError(ValueError):
    """A scene or scene-config value out of its allowed range."""


def _check(cond: bool, name: str, value, allowed: str) -> None:
    if not cond:
        raise SceneError(f"{name} = {value!r} is out of range: {allowed}")


@dataclass(frozen=True)
class LightProbe:
    """A point light at ``position`` (mm, inside the eye) on a shaft entering at ``trocar``.

    Illumination falls off with distance and with the angle from ``axis`` (a unit vector); beyond
    ``half_angle_deg`` it is dark.
    """

    position: tuple[float, float, float]
    trocar: tuple[float, float, float]
    axis: tuple[float, float, float]
    half_angle_deg: float = 55.0

    def to_dict(self) -> dict:
        return {"position": list(map(float, self.position)), "trocar": list(map(float, self.trocar)),
                "axis": list(map(float, self.axis)), "half_angle_deg": float(self.half_angle_deg)}


@dataclass(frozen=True)
class Target:
    """A target point: ``floating`` in the vitreous or ``retinal`` on the sphere. ``xyz`` in mm."""

    xyz: tuple[float, float, float]
    kind: TargetKind

    def to_dict(self) -> dict:
        return {"xyz": [float(v) for v in self.xyz], "kind": self.kind}


@dataclass(frozen=True)
class Scene:
    """One frame's (or one episode start's) full 3-D state."""

    camera: g.Camera
    light: LightProbe
    rcm: tuple[float, float, float]
    pose: g.Pose
    target: Target
    eye_radius: float = g.EYE_RADIUS_MM
    visible_radius: float = g.VISIBLE_RADIUS_MM
    texture_seed: int = 0

    @property
    def tip(self) -> np.ndarray:
        return g.tip_position(np.asarray(self.rcm), self.pose)

    @property
    def L(self) -> np.ndarray:
        return np.asarray(self.light.position, dtype=float)

    def with_pose(self, pose: g.Pose) -> "Scene":
        return replace(self, pose=pose)

    def to_dict(self) -> dict:
        """The metadata fields every frame and episode records (docs/ARCHITECTURE.md, Frames)."""
        return {
            "camera": self.camera.to_dict(),
            "light": [float(v) for v in self.light.position],
            "light_probe": self.light.to_dict(),
            "rcm": [float(v) for v in self.rcm],
            "pose": self.pose.to_dict(),
            "target": self.target.to_dict(),
            "eye_radius": float(self.eye_radius),
            "visible_radius": float(self.visible_radius),
            "texture_seed": int(self.texture_seed),
        }

    @staticmethod
    def from_dict(d: dict) -> "Scene":
        lp = d.get("light_probe") or {"position": d["light"], "trocar": d["light"],
                                       "axis": _unit(-np.asarray(d["light"], float) + [0, 0, -12.0])}
        return Scene(
            camera=g.Camera(**d["camera"]),
            light=LightProbe(tuple(lp["position"]), tuple(lp["trocar"]), tuple(lp["axis"]),
                             lp.get("half_angle_deg", 55.0)),
            rcm=tuple(d["rcm"]),
            pose=g.Pose(**d["pose"]),
            target=Target(tuple(d["target"]["xyz"]), d["target"]["kind"]),
            eye_radius=d.get("eye_radius", g.EYE_RADIUS_MM),
            visible_radius=d.get("visible_radius", g.VISIBLE_RADIUS_MM),
            texture_seed=int(d.get("texture_seed", 0)),
        ).validated()

    def validated(self) -> "Scene":
        """Raise :class:`SceneError` naming the first field out of range; return self."""
        R = self.eye_radius
        _check(isinstance(self.camera.size, (int, np.integer)) and not isinstance(self.camera.size, bool),
               "camera.size", self.camera.size, "an integer number of pixels ≥ 64")
        _check(self.camera.size >= 64, "camera.size", self.camera.size, "an integer number of pixels ≥ 64")
        _check(self.camera.z_mm > R, "camera.z_mm", self.camera.z_mm, f"> eye radius {R} mm (outside the eye)")
        _check(self.camera.focal_px > 0, "camera.focal_px", self.camera.focal_px, "> 0")
        L = np.asarray(self.light.position, float)
        _check(bool(np.linalg.norm(L) < R - 0.5), "light.position", list(L),
               f"inside the eye: |L| < {R - 0.5} mm")
        _check(0.0 < self.light.half_angle_deg <= 90.0, "light.half_angle_deg", self.light.half_angle_deg,
               "(0, 90] degrees")
        rcm = np.asarray(self.rcm, float)
        _check(abs(np.linalg.norm(rcm) - R) < 1e-3, "rcm", list(rcm), f"on the sphere: |rcm| = {R} mm ± 1e-3")
        t = np.asarray(self.target.xyz, float)
        _check(self.target.kind in ("floating", "retinal"), "target.kind", self.target.kind,
               "'floating' or 'retinal'")
        _check(bool(np.linalg.norm(t) <= R + 1e-6), "target.xyz", list(t), f"inside the eye: |xyz| ≤ {R} mm")
        _check(bool(t[0] ** 2 + t[1] ** 2 < R * R) and g.tip_clearance(t, R) >= -1e-6, "target.xyz", list(t),
               "not below the retina: z ≥ retina_z(x, y)")
        _check(self.pose.r_mm > 0, "pose.r_mm", self.pose.r_mm, "> 0")
        return self


def _unit(v) -> tuple[float, float, float]:
    v = np.asarray(v, dtype=float)
    return tuple(float(x) for x in v / np.linalg.norm(v))


def sphere_point(azimuth_deg: float, elevation_deg: float, radius: float = g.EYE_RADIUS_MM) -> np.ndarray:
    """A point on the sphere at the given azimuth (about +z from +x) and elevation above z = 0."""
    az, el = g.rad(azimuth_deg), g.rad(elevation_deg)
    return radius * np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])


# --------------------------------------------------------------------------- configuration


@dataclass
class SceneConfig:
    """Defaults and jitter for scenes (structured config group ``scene``). mm and degrees."""

    image_size: int = num(512, 64, 4096, "px", integer=True)
    camera_z_mm: float = num(100.0, 12.5, 10_000.0, "mm")
    fov_fill: float = num(0.95, 0.1, 1.5)
    # cannula trocar on the sphere
    trocar_azimuth_deg: float = num(180.0, -360.0, 360.0, "deg")
    trocar_elevation_deg: float = num(30.0, -89.9, 89.9, "deg")
    trocar_azimuth_jitter_deg: float = num(0.0, 0.0, 180.0, "deg")
    # light probe: its tip, its trocar and cone
    light_xyz: tuple[float, float, float] = (1.0, 5.5, -1.0)
    light_jitter_mm: float = num(0.0, 0.0, 5.0, "mm")
    light_trocar_azimuth_deg: float = num(90.0, -360.0, 360.0, "deg")
    light_trocar_elevation_deg: float = num(30.0, -89.9, 89.9, "deg")
    light_aim: tuple[float, float, float] = (0.0, -1.0, -12.0)
    light_half_angle_deg: float = num(55.0, 1.0, 180.0, "deg")
    # initial cannula pose, given by where its tip starts
    start_tip_xyz: tuple[float, float, float] = (-3.5, 0.0, -3.0)
    start_tip_jitter_mm: float = num(0.5, 0.0, 5.0, "mm")
    start_azimuth_jitter_deg: float = num(8.0, 0.0, 90.0, "deg")
    # targets
    floating_fraction: float = num(TABLE_II["floating"]["percent"] / 100.0, 0.0, 1.0)
    min_floating_clearance_mm: float = num(0.5, 0.0, 10.0, "mm")
    require_target_shadow_visible: bool = True
    target_margin_mm: float = num(0.3, 0.0, 3.0, "mm")  # targets and their shadows stay this far inside the visible rim

    def validate(self) -> "SceneConfig":
        check_ranges(self, "scene", SceneError)
        _check(isinstance(self.image_size, int) and not isinstance(self.image_size, bool) and self.image_size >= 64,
               "scene.image_size", self.image_size, "an integer ≥ 64")
        _check(self.camera_z_mm > g.EYE_RADIUS_MM, "scene.camera_z_mm", self.camera_z_mm, "> 12 mm")
        _check(0.1 <= self.fov_fill <= 1.5, "scene.fov_fill", self.fov_fill, "[0.1, 1.5]")
        _check(0.0 <= self.floating_fraction <= 1.0, "scene.floating_fraction", self.floating_fraction, "[0, 1]")
        _check(np.linalg.norm(self.light_xyz) < g.EYE_RADIUS_MM - 0.5, "scene.light_xyz", list(self.light_xyz),
               "inside the eye: |L| < 11.5 mm")
        _check(self.light_jitter_mm >= 0, "scene.light_jitter_mm", self.light_jitter_mm, "≥ 0")
        _check(np.linalg.norm(self.start_tip_xyz) < g.EYE_RADIUS_MM, "scene.start_tip_xyz",
               list(self.start_tip_xyz), "inside the eye")
        _check(-90.0 < self.trocar_elevation_deg < 90.0, "scene.trocar_elevation_deg", self.trocar_elevation_deg,
               "(-90, 90) degrees")
        return self

    def camera(self) -> g.Camera:
        return g.Camera.fitting(self.image_size, self.camera_z_mm, self.fov_fill)


# --------------------------------------------------------------------------- samplers


def sample_target(rng: np.random.Generator, cfg: SceneConfig, kind: TargetKind | None = None,
                  light: np.ndarray | None = None, max_tries: int = 10_000) -> Target:
    """One random target following Table II, rejection-sampled into the visible range.

    Floating targets keep ``min_floating_clearance_mm`` above the retina; with
    ``require_target_shadow_visible`` their shadow from ``light`` must fall inside the visible range.
    """
    if kind is None:
        kind = "floating" if rng.random() < cfg.floating_fraction else "retinal"
    spec = TABLE_II[kind]
    mean, std = np.asarray(spec["mean"]), np.sqrt(spec["var"])
    lim = g.VISIBLE_RADIUS_MM - cfg.target_margin_mm
    for _ in range(max_tries):
        p = rng.normal(mean, std)
        if p[0] ** 2 + p[1] ** 2 > lim**2:
            continue
        if kind == "retinal":
            p[2] = float(g.retina_z(p[0], p[1]))
            return Target(tuple(float(v) for v in p), "retinal")
        if g.tip_clearance(p) < cfg.min_floating_clearance_mm or np.linalg.norm(p) >= g.EYE_RADIUS_MM:
            continue
        if cfg.require_target_shadow_visible and light is not None:
            s = g.shadow_point(light, p)
            if s[0] ** 2 + s[1] ** 2 > lim**2:
                continue
        return Target(tuple(float(v) for v in p), "floating")
    raise SceneError(f"could not sample a {kind} target in {max_tries} tries: check scene.light_xyz and margins")


def sample_light(rng: np.random.Generator, cfg: SceneConfig) -> LightProbe:
    """The light probe with its configured jitter applied."""
    L = np.asarray(cfg.light_xyz, float)
    if cfg.light_jitter_mm > 0:
        L = L + rng.normal(0.0, cfg.light_jitter_mm, 3)
        n = np.linalg.norm(L)
        if n > g.EYE_RADIUS_MM - 1.0:
            L *= (g.EYE_RADIUS_MM - 1.0) / n
    trocar = sphere_point(cfg.light_trocar_azimuth_deg, cfg.light_trocar_elevation_deg)
    return LightProbe(tuple(float(v) for v in L), tuple(float(v) for v in trocar),
                      _unit(np.asarray(cfg.light_aim) - L), cfg.light_half_angle_deg)


def sample_scene(rng: np.random.Generator, cfg: SceneConfig, target: Target | None = None,
                 kind: TargetKind | None = None, texture_seed: int | None = None) -> Scene:
    """A full random scene: light, trocar, start pose (with jitter) and a Table II target."""
    cfg.validate()
    light = sample_light(rng, cfg)
    az = cfg.trocar_azimuth_deg + (rng.uniform(-1, 1) * cfg.trocar_azimuth_jitter_deg
                                   if cfg.trocar_azimuth_jitter_deg > 0 else 0.0)
    rcm = sphere_point(az, cfg.trocar_elevation_deg)
    # start tip rotates with the trocar azimuth so the cannula keeps entering from the same side
    rot = g.rad(az - cfg.trocar_azimuth_deg)
    c, s = math.cos(rot), math.sin(rot)
    t0 = np.asarray(cfg.start_tip_xyz, float)
    tip = np.array([c * t0[0] - s * t0[1], s * t0[0] + c * t0[1], t0[2]])
    if cfg.start_tip_jitter_mm > 0:
        tip = tip + rng.normal(0.0, cfg.start_tip_jitter_mm, 3)
    pose = g.pose_from_tip(rcm, tip)
    if cfg.start_azimuth_jitter_deg > 0:
        pose = g.step_pose(pose, d_azimuth_deg=float(rng.uniform(-1, 1) * cfg.start_azimuth_jitter_deg))
    if target is None:
        target = sample_target(rng, cfg, kind, light=np.asarray(light.position))
    tex = int(rng.integers(0, 2**31 - 1)) if texture_seed is None else int(texture_seed)
    return Scene(cfg.camera(), light, tuple(float(v) for v in rcm), pose, target, texture_seed=tex).validated()


def episode_rng(seed: int, index: int) -> np.random.Generator:
    """Independent generator for episode ``index`` of a run seeded with ``seed``."""
    return np.random.default_rng(np.random.SeedSequence([int(seed), int(index)]))


def run_rng(seed: int, index: int) -> np.random.Generator:
    """Episode ``index``'s run-noise stream (robot, rendering, marks, perception noise), independent of its scene stream."""
    return np.random.default_rng(np.random.SeedSequence([int(seed), int(index), 1]))


def benchmark_scenes(cfg: SceneConfig, n: int = BENCHMARK_SIZE, seed: int = BENCHMARK_SEED) -> list[Scene]:
    """The reproducible benchmark set: scene k is drawn from ``episode_rng(seed, k)``."""
    return [sample_scene(episode_rng(seed, k), cfg) for k in range(n)]


def config_dict(cfg: SceneConfig) -> dict:
    return asdict(cfg)


__all__ = [
    "BENCHMARK_SEED", "BENCHMARK_SIZE", "TABLE_II", "LightProbe", "Scene", "SceneConfig", "SceneError",
    "Target", "benchmark_scenes", "episode_rng", "run_rng", "sample_light", "sample_scene", "sample_target", "sphere_point",
]


def scene_config_from(cfg) -> SceneConfig:
    """Build a validated :class:`SceneConfig` from a mapping (e.g. Hydra's ``cfg.scene``).

    Unknown keys fail with their name, so a typo in an override is caught at start-up.
    """
    d = dict(cfg)
    known = {f.name for f in fields(SceneConfig)}
    unknown = sorted(set(d) - known)
    if unknown:
        raise SceneError(f"unknown scene config key(s) {unknown}; allowed: {sorted(known)}")
    for k in ("light_xyz", "light_aim", "start_tip_xyz"):
        if k in d:
            d[k] = tuple(float(v) for v in d[k])
    return SceneConfig(**d).validate()
