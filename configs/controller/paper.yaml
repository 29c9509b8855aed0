# The paper's controller (eyels.control.paper), defaults from §IV-A. Pixel thresholds are given at
# 1024 px and scaled to the frame size (eyels.control.base.scale_px).
name: paper
sigma_align_ang: 3.0    # deg, angle-based horizontal alignment (σ_align^ang)
sigma_align_dis: 2.0    # px at 1024, distance-based horizontal alignment (σ_align^dis)
sigma_close: 100.0      # px at 1024, angle → distance alignment switch (σ_close)
sigma_app: 15.0         # px at 1024, overlap threshold: arrival, safety, p_esp ≈ ts (σ_app)
delta_v_deg: 0.5        # ΔV
delta_h_deg: 0.5        # ΔH
delta_r_mm: 0.067       # ΔR
lost_patience: 10       # frames of missing input in a row before giving up (outcome lost)
maintain_h: true        # keep the horizontal alignment every frame after the first alignment
enable_compensation: hold_view   # enabling shadow: hold_view | concurrent (literal; loses the tip, see paper.py)
on_shadow_lost: reenable   # reenable (paper Fig. 3: enabling shadow "maintained during runtime") | hold (no blind motion, lost after lost_patience)
sigma_merge: 40.0          # px at 1024: reenable treats a shadow lost this close to the cannula image as overlap → safety
