# Oracle perception: the Observation from the scene's exact projections (the paper's simulator).
_target_: eyels.sim.oracle.OraclePerception
trocar: given             # given (hand-marked) | estimated (least squares from probing lines, paper §II-A)
occlusion: true           # hide the shadow tip when the cannula capsule is in front of it
shadow_dir_back_mm: 0.5   # shadow direction from the shadow of the point this far back along the shaft
tip_dir_back_mm: 1.0      # cannula direction from the image of the point this far back along the shaft
mark_error_px: 0.0        # Gaussian error of the hand marks (px of the actual frame)
cannula_radius_mm: 0.32   # capsule radius for the occlusion test (23 G)
probe_span_deg: 1.0       # trocar probing: azimuth ± this span, in ΔH = 0.5° steps
