# Renderer appearance (eyels.render.RenderConfig). The image size comes from the scene (scene.image_size).
# Pixel amounts (blur_px, glow_px) are given at 1024 px and scaled with the frame size.
image_size: null
texture_path: null
texture_fill: 0.92
ambient: 0.20
light_gain: 1.25
light_falloff_power: 2.0
cone_edge: 0.12
beam_focus: 0.6
shadow_strength: 0.93
shadow_softness_mm: 0.035
target_shadow_strength: 0.75
vignetting: 0.45
blur_px: [0.5, 1.3]
noise_sigma: 2.5
color_jitter: 0.04
brightness_jitter: 0.06
render_light_probe: true
glow_px: 18.0
cannula_albedo: [0.50, 0.51, 0.54]
cannula_specular: 1.6
cannula_shininess: 40.0
texture_cache: 6
