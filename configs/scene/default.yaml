# Scene defaults and jitter (eyels.scene.SceneConfig). mm and degrees.
image_size: 512
camera_z_mm: 100.0
fov_fill: 0.95
trocar_azimuth_deg: 180.0
trocar_elevation_deg: 30.0
trocar_azimuth_jitter_deg: 0.0
light_xyz: [1.0, 5.5, -1.0]
light_jitter_mm: 0.0
light_trocar_azimuth_deg: 90.0
light_trocar_elevation_deg: 30.0
light_aim: [0.0, -1.0, -12.0]
light_half_angle_deg: 55.0
start_tip_xyz: [-3.5, 0.0, -3.0]
start_tip_jitter_mm: 0.5
start_azimuth_jitter_deg: 8.0
floating_fraction: 0.4678
min_floating_clearance_mm: 0.5
require_target_shadow_visible: true
target_margin_mm: 0.3
