"""The renderer's appearance settings (structured config group ``render``).

Geometry (image size, camera, light, cannula, target) lives in the :class:`eyels.scene.Scene`;
this dataclass holds only how a frame *looks*: lighting levels, texture, optics and sensor
effects. Pixel amounts (blur, glow) are given at 1024 px and scaled with ``geometry.px_scale``.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from pathlib import Path


class RenderError(ValueError):
    """A render-config value (or a texture file) that is out of its allowed range."""


def _check(cond: bool, name: str, value, allowed: str) -> None:
    if not cond:
        raise RenderError(f"render.{name} = {value!r} is out of range: {allowed}")


@dataclass
class RenderConfig:
    """How frames look. All randomness per frame comes from the rng passed to ``Renderer.render``."""

    #: optional frame size the renderer is built for (px); scenes of another size are refused. None = any.
    image_size: int | None = None
    #: a fundus photograph (PNG/JPEG) mapped onto the sphere; None = procedural fundus from scene.texture_seed
    texture_path: str | None = None
    #: photo: fraction of the photo's shorter side that maps onto the visible disk's diameter
    texture_fill: float = 0.92
    # --- lighting (linear display units: 1.0 ≈ full white for a white surface)
    ambient: float = 0.20  #: diffuse light reaching everything (scattered / microscope), relative to the spot
    light_gain: float = 1.25  #: exposure of the light probe's direct light (peak irradiance on the visible retina)
    light_falloff_power: float = 2.0  #: irradiance ∝ 1 / distance**power
    cone_edge: float = 0.12  #: fraction of the half-angle over which the cone fades to dark at its rim
    beam_focus: float = 0.6  #: 0 = flat beam; 1 = all light in a Gaussian core about the probe's axis
    shadow_strength: float = 0.93  #: fraction of the direct light a shadow removes
    shadow_softness_mm: float = 0.035  #: penumbra half-width, measured at the occluder (mm)
    target_shadow_strength: float = 0.75  #: a membrane is translucent: its shadow is lighter
    vignetting: float = 0.45  #: darkening at the rim of the field of view (0 = none)
    # --- optics and sensor (seeded per frame)
    blur_px: tuple[float, float] = (0.5, 1.3)  #: Gaussian blur sigma range at 1024 px
    noise_sigma: float = 2.5  #: sensor noise std, grey levels (0..255)
    color_jitter: float = 0.04  #: per-channel gain std
    brightness_jitter: float = 0.06  #: overall gain std
    gamma: float = 1.0  #: the sensor's response: output ∝ input^(1/gamma)
    # --- objects
    render_light_probe: bool = True
    glow_px: float = 18.0  #: radius of the light-probe tip's glow at 1024 px
    cannula_albedo: tuple[float, float, float] = (0.50, 0.51, 0.54)
    cannula_specular: float = 1.6
    cannula_shininess: float = 40.0
    # --- caching
    texture_cache: int = 6  #: how many fundus textures / lit backgrounds to keep

    def validate(self) -> "RenderConfig":
        s = self.image_size
        if s is not None:
            _check(isinstance(s, int) and not isinstance(s, bool), "image_size", s, "an integer number of pixels ≥ 64")
            _check(s >= 64, "image_size", s, "an integer number of pixels ≥ 64")
        if self.texture_path is not None:
            p = Path(str(self.texture_path)).expanduser()
            _check(p.is_file(), "texture_path", str(self.texture_path), "an existing image file (PNG/JPEG/...)")
        _check(0.1 <= self.texture_fill <= 1.5, "texture_fill", self.texture_fill, "[0.1, 1.5]")
        _check(0.0 <= self.ambient <= 2.0, "ambient", self.ambient, "[0, 2]")
        _check(0.0 <= self.light_gain <= 10.0, "light_gain", self.light_gain, "[0, 10]")
        _check(0.0 <= self.light_falloff_power <= 4.0, "light_falloff_power", self.light_falloff_power, "[0, 4]")
        _check(0.01 <= self.cone_edge <= 1.0, "cone_edge", self.cone_edge, "[0.01, 1]")
        _check(0.0 <= self.beam_focus <= 1.0, "beam_focus", self.beam_focus, "[0, 1]")
        _check(0.0 <= self.shadow_strength <= 1.0, "shadow_strength", self.shadow_strength, "[0, 1]")
        _check(0.0 <= self.target_shadow_strength <= 1.0, "target_shadow_strength", self.target_shadow_strength,
               "[0, 1]")
        _check(0.0 <= self.shadow_softness_mm <= 0.3, "shadow_softness_mm", self.shadow_softness_mm, "[0, 0.3] mm")
        _check(0.0 <= self.vignetting <= 1.0, "vignetting", self.vignetting, "[0, 1]")
        b = tuple(self.blur_px)
        _check(len(b) == 2 and 0.0 <= b[0] <= b[1] <= 10.0, "blur_px", list(b), "[lo, hi] with 0 ≤ lo ≤ hi ≤ 10 px")
        _check(0.0 <= self.noise_sigma <= 50.0, "noise_sigma", self.noise_sigma, "[0, 50] grey levels")
        _check(0.0 <= self.color_jitter <= 0.5, "color_jitter", self.color_jitter, "[0, 0.5]")
        _check(0.0 <= self.brightness_jitter <= 0.5, "brightness_jitter", self.brightness_jitter, "[0, 0.5]")
        _check(0.3 <= self.gamma <= 3.0, "gamma", self.gamma, "[0.3, 3]")
        _check(0.0 <= self.glow_px <= 200.0, "glow_px", self.glow_px, "[0, 200] px")
        _check(len(self.cannula_albedo) == 3 and all(0 <= c <= 1 for c in self.cannula_albedo), "cannula_albedo",
               list(self.cannula_albedo), "three values in [0, 1]")
        _check(isinstance(self.texture_cache, int) and self.texture_cache >= 1, "texture_cache", self.texture_cache,
               "an integer ≥ 1")
        return self


_TUPLES = {"blur_px", "cannula_albedo"}


def render_config_from(cfg) -> RenderConfig:
    """Build a validated :class:`RenderConfig` from a mapping (e.g. Hydra's ``cfg.render``).

    Unknown keys fail with their name, so a typo in an override is caught at start-up.
    """
    if cfg is None:
        return RenderConfig().validate()
    if isinstance(cfg, RenderConfig):
        return cfg.validate()
    d = dict(cfg)
    known = {f.name for f in fields(RenderConfig)}
    unknown = sorted(set(d) - known)
    if unknown:
        raise RenderError(f"unknown render config key(s) {unknown}; allowed: {sorted(known)}")
    for k in _TUPLES & set(d):
        d[k] = tuple(float(v) for v in d[k])
    return RenderConfig(**d).validate()
