# The metric controller (eyels.control.metric): the paper's theorem used directly. Calibrated light,
# camera (intrinsics: Camera.fitting(obs.size, camera_z_mm, fov_fill) — the scene defaults) and eye
# radius; trocar from its hand-marked pixel on the sphere's near side; servo in millimetres.
name: metric
light_xyz: [1.0, 5.5, -1.0]   # calibrated light-probe position (mm)
light_error_mm: 0.0           # calibration error added to light_xyz (the sweep: 0–1 mm) ...
light_error_dir: [1.0, 0.0, 0.0]  # ... along this direction
camera_z_mm: 100.0
fov_fill: 0.95
eye_radius_mm: 12.0
tip_source: triangulate       # triangulate (the theorem; kinematics while the shadow hides) | kinematics |
                              # auto (floating targets: triangulate, retinal ones: kinematics)
standoff_mm: 0.10
max_step_mm: 0.5
descent_frac: 0.5
min_clearance_mm: 0.05
tol_mm: 0.004
offset_gain: 1.0
offset_window: 1              # the offset: median of the last this many accepted triangulations
offset_gate_mm: 0.15          # a triangulated tip's offset from the kinematics jumping more than this from the
                              # estimate (after the first): rejected (0: off)
offset_reacquire: 3           # ... unless this many rejected ones in a row agree within the gate
offset_arm: 1                 # the gate (and offset_freeze_px) act only after this many triangulations were taken
offset_rim_px: 0.0            # no triangulation while the shadow tip is this close to the view's rim (px at 1024; 0: off)
offset_freeze_px: 0.0         # no new triangulation while the shadow tip is this close to the target shadow (px at 1024; 0: off)
max_ray_gap_mm: 0.0           # no triangulation whose camera and light rays miss each other by more (mm; 0: off): not this tip's shadow
arrive_check_px: 0.0          # arrival refused (lost) while the tip's image is farther than this from the goal's projection (px at 1024; 0: off)
retinal_px: 1.0
min_sin: 0.02
lost_patience: 5
