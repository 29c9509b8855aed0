"""The servo's phases and the transitions between them (:data:`TRANSITIONS`), decided each frame by :func:`next_phase`
from the estimate and the shield's limits."""

from __future__ import annotations

import enum
import math
from dataclasses import replace

from eyels.contracts import Command
from eyels.control.base import scale_px
from eyels.control.servo.config import ServoConfig
from eyels.control.servo.estimator import Estimate, ServoMemory
from eyels.control.shield import Certificate


class Phase(str, enum.Enum):
    PROBE = "probe"  # three moves for the tip's image Jacobian
    ENABLE_SHADOW = "enable_shadow"  # certified descent until the shadow first shows
    PROBE_SHADOW = "probe_shadow"  # three moves for the shadow's image Jacobian
    SLIDE = "slide"  # the two-task servo along the light ray through the target
    WIDEN = "widen"  # back up the ray for samples spanning more of the way
    ENDGAME = "endgame"  # the shadow hidden near the ray's end: descend on the joints to the goal (sticky)
    SHADOW_LOST = "shadow_lost"  # the shadow gone mid-approach: certified descent until it shows again
    RETREAT = "retreat"  # the shadow hidden under the cannula: the tip is low, rise along the camera ray
    HOLD = "hold"  # perhaps a dropped frame: wait
    ARRIVE = "arrive"  # the paper's StartiOCT


P = Phase
_SEEN = {P.PROBE_SHADOW, P.SLIDE, P.WIDEN, P.ENDGAME, P.SHADOW_LOST, P.RETREAT, P.HOLD, P.ARRIVE}
#: phase → the phases the next frame may be in (the phase a frame was decided in, not the verdicts)
TRANSITIONS: dict[Phase, frozenset[Phase]] = {
    P.PROBE: frozenset({P.PROBE, P.ENABLE_SHADOW, P.PROBE_SHADOW, P.RETREAT}),
    P.ENABLE_SHADOW: frozenset({P.ENABLE_SHADOW, P.PROBE_SHADOW, P.SLIDE, P.RETREAT, P.HOLD}),
    P.PROBE_SHADOW: frozenset(_SEEN),
    P.SLIDE: frozenset(_SEEN),
    P.WIDEN: frozenset(_SEEN),
    P.ENDGAME: frozenset({P.ENDGAME, P.ARRIVE, P.SLIDE, P.PROBE_SHADOW}),
    P.SHADOW_LOST: frozenset(_SEEN),
    P.RETREAT: frozenset(_SEEN | {P.ENABLE_SHADOW}),
    P.HOLD: frozenset(_SEEN),
    P.ARRIVE: frozenset({P.ARRIVE}),
}


def _abort(why: str, mem: ServoMemory) -> tuple[Phase | Command, ServoMemory]:
    return Command(abort=why, phase="lost"), mem


def next_phase(cfg: ServoConfig, mem: ServoMemory, est: Estimate, cert: Certificate, size: int
               ) -> tuple[Phase | Command, ServoMemory]:
    """This frame's phase, or a verdict (give up, with the reason); the memory's counters updated."""
    if est.A is None:
        return P.PROBE, mem
    if est.u is None or est.u_t is None:
        return _abort("the light tip coincides with the cannula tip or the target in the image", mem)
    was = P(mem.phase) if mem.phase in P._value2member_map_ else P.SLIDE
    if mem.shadow_seen and was is not P.ENDGAME:
        last = mem.samples[-1] if mem.samples else None  # the shadow seen, no new light-ray sample: count
        n = mem.unsampled + 1 if last == mem.unsampled_ref else 0
        mem = replace(mem, unsampled=n, unsampled_ref=last)
        if n >= cfg.sample_patience:
            return _abort(f"no new light-ray sample for {n} frames with the cannula shadow seen (degenerate light "
                          "for this approach: the shadow's way onto the target shadow is not seen)", mem)
    sh, fit = est.sh, est.fit
    usable = fit is not None and fit.n >= 3
    if sh is None and was is P.SLIDE and mem.near_end and usable and mem.widen < cfg.max_widen \
            and (fit.span_px < cfg.widen_ratio * est.d_min or est.unc_bad):
        return P.WIDEN, replace(mem, widen=mem.widen + 1)  # extrapolating further than sampled: back up the ray
    if sh is None and was is P.WIDEN and fit is not None:
        return P.WIDEN, mem
    if was is P.ENDGAME or (sh is None and mem.shadow_seen and mem.near_end and usable and was is not P.WIDEN):
        return P.ENDGAME, mem
    if sh is not None:
        if est.B is None:
            return P.PROBE_SHADOW, mem
        e_tip, e_sh = est.tip - est.target, sh - est.ts
        if (not mem.retinal and math.hypot(*e_tip) <= est.tol and abs(float(e_sh @ est.u_t)) <= est.tol
                and abs(float(e_sh[0] * -est.u_t[1] + e_sh[1] * est.u_t[0])) <= est.across):
            return P.ARRIVE, mem  # the tip on the target, the shadow on its shadow along the light line
        return P.SLIDE, mem  # (the slide backs up the ray itself while widening)
    if mem.shadow_seen and 0 < mem.shadow_gone <= cfg.dropout_frames:
        return P.HOLD, mem
    if mem.shadow_seen:
        mem = replace(mem, shadow_lost_frames=mem.shadow_lost_frames + 1)
        if mem.shadow_lost_frames >= cfg.shadow_patience:
            return _abort(f"cannula shadow lost for {mem.shadow_lost_frames} frames away from the target "
                          "(hidden under the cannula: degenerate light?)", mem)
    if cert.hidden:
        if was is not P.RETREAT:  # by the last sample, not their count: that stops changing at max_samples
            last = mem.samples[-1] if mem.samples else None
            n_ret = mem.retreats + 1 if last == mem.retreat_ref else 1
            mem = replace(mem, retreats=n_ret, retreat_ref=last)
            if n_ret > cfg.max_retreats:
                return _abort(f"the cannula shadow hid under the cannula {n_ret} times without a usable light-ray "
                              "sample (degenerate light: light, tip and shadow aligned with the shaft)", mem)
        return P.RETREAT, mem
    return (P.SHADOW_LOST if mem.shadow_seen else P.ENABLE_SHADOW), mem


def cert_check(cfg: ServoConfig, mem: ServoMemory, est: Estimate, cert: Certificate, size: int
               ) -> tuple[Estimate, ServoMemory]:
    """A retinal target's light-ray fit ending above the retina the visible gap certifies (h below the tip, the
    shadow over three occlusion radii from it) is wrong — a few samples far from the end, extrapolated: neither goal
    nor floor from it; the slide goes on, on the certificate."""
    h = cert.h if cert.visible else None
    if (mem.retinal and est.fit is not None and h is not None and est.gap is not None
            and est.gap > 3.0 * scale_px(cfg.occlusion_px, size) and float(est.fit.end[2]) > float(est.v[2]) - h):
        est = replace(est, fit=None, goal=None, floor=-math.inf, retina=-math.inf)
        mem = replace(mem, goal=None, phase="slide" if mem.phase == "endgame" else mem.phase)
    return est, mem
