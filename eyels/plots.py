"""Closed-loop figures: Fig. 7-like altitudes, Fig. 8-like depth trajectories, an annotated episode GIF.

Matplotlib (Agg) for the figures; OpenCV draws the GIF overlays on rendered frames (:class:`eyels.render.Renderer`).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from eyels import geometry as g
from eyels.io import write_with
from eyels.render import Renderer, render_config_from

_COLORS = {"floating": "tab:blue", "retinal": "tab:orange"}


def _mpl():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def fig7_altitude(rows: list[dict], path: Path) -> None:
    """Per target type: the tip's final altitude to the target (dz) and to the retina (clearance)."""
    plt = _mpl()
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2), sharey=False)
    for ax, kind in zip(axes, ("floating", "retinal")):
        sel = [r for r in rows if r["kind"] == kind]
        ok = [r for r in sel if r["outcome"] == "success"]
        bad = [r for r in sel if r["outcome"] != "success"]
        x = np.arange(len(ok))
        ax.scatter(x, [r["dz"] for r in ok], s=6, label="to target (dz)", color="tab:green")
        ax.scatter(x, [r["clearance"] for r in ok], s=6, label="to retina (clearance)", color="tab:red", alpha=0.6)
        if bad:
            xb = np.arange(len(ok), len(ok) + len(bad))
            ax.scatter(xb, [r["clearance"] for r in bad], s=10, marker="x", color="k",
                       label=f"not success ({len(bad)}): clearance at last step")
        ax.axhline(0.0, color="k", lw=0.8)
        ax.set_title(f"{kind} targets: {len(ok)} success of {len(sel)}")
        ax.set_xlabel("episode (successes, then failures)")
        ax.set_ylabel("relative altitude of the tip (mm)")
        ax.legend(fontsize=8, loc="best")
    fig.suptitle("Fig. 7-like: tip altitude to the target and to the retina at arrival")
    fig.tight_layout()
    write_with(path, lambda p: fig.savefig(p, dpi=110))
    plt.close(fig)


def fig8_depth(results: list, path: Path) -> None:
    """Tip depth (z) against step index for recorded episodes (one floating, one retinal)."""
    plt = _mpl()
    fig, axes = plt.subplots(1, max(1, len(results)), figsize=(5.5 * max(1, len(results)), 4.2), squeeze=False)
    for ax, res in zip(axes[0], results):
        tr = res.trajectory
        steps = [s.step for s in tr]
        z = [s.tip[2] for s in tr]
        rz = [float(g.retina_z(s.tip[0], s.tip[1], res.scene.eye_radius)) for s in tr]
        ax.plot(steps, z, color="tab:blue", label="tip z")
        ax.plot(steps, rz, color="tab:red", lw=0.8, ls="--", label="retina below the tip")
        ax.axhline(res.scene.target.xyz[2], color="tab:green", lw=1.0, label="target z")
        phases = [s.command.phase for s in tr]
        for ph, col in (("safety", "tab:red"), ("align_h", "0.85"), ("enable_shadow", "tab:purple")):
            xs = [st for st, p in zip(steps, phases) if p == ph]
            if xs:
                ax.scatter(xs, [z[i] for i, p in enumerate(phases) if p == ph], s=4, color=col, zorder=3,
                           label=f"{ph} steps ({len(xs)})")
        ax.set_title(f"episode {res.episode} ({res.kind}): {res.outcome} at step {res.steps}")
        ax.set_xlabel("step index")
        ax.set_ylabel("z (mm)")
        ax.legend(fontsize=7, loc="best")
    fig.suptitle("Fig. 8-like: tip depth along the approach")
    fig.tight_layout()
    write_with(path, lambda p: fig.savefig(p, dpi=110))
    plt.close(fig)


# --------------------------------------------------------------------------- GIF


def _renderer(render_cfg: dict):
    """A ``render(scene, rng) -> image`` function (the project's renderer)."""
    r = Renderer(render_config_from(render_cfg or {}))
    return lambda scene, rng: np.ascontiguousarray(np.asarray(r.render(scene, rng).image)[..., :3], np.uint8)


def _pt(p):
    return int(round(float(p[0]))), int(round(float(p[1])))


def _line(img, a, d, color, n):
    import cv2

    if a is None or d is None:
        return
    a, d = np.asarray(a, float), np.asarray(d, float)
    L = 3.0 * n
    cv2.line(img, _pt(a - L * d), _pt(a + L * d), color, 1, cv2.LINE_AA)


def annotate(img: np.ndarray, obs, cmd, esp, step: int) -> np.ndarray:
    """Draw the controller's view on ``img`` (RGB): points, fitted lines, p_esp and the command."""
    import cv2

    img = img.copy()
    n = img.shape[0]
    s = max(1, n // 256)
    if obs.tip is not None:
        _line(img, obs.tip, obs.tip_dir, (255, 90, 90), n)
        cv2.circle(img, _pt(obs.tip), 3 * s, (255, 40, 40), -1)
    if obs.shadow_tip is not None:
        _line(img, obs.shadow_tip, obs.shadow_dir, (90, 160, 255), n)
        cv2.circle(img, _pt(obs.shadow_tip), 3 * s, (40, 120, 255), -1)
    lp, t = np.asarray(obs.light_tip, float), np.asarray(obs.target, float)
    if np.linalg.norm(t - lp) > 0:
        _line(img, lp, (t - lp) / np.linalg.norm(t - lp), (230, 230, 80), n)
    cv2.circle(img, _pt(obs.target), 5 * s, (60, 255, 60), 1 * s)
    cv2.drawMarker(img, _pt(obs.target_shadow), (30, 160, 30), cv2.MARKER_TILTED_CROSS, 9 * s, 1 * s)
    cv2.drawMarker(img, _pt(lp), (255, 255, 0), cv2.MARKER_STAR, 9 * s, 1)
    if esp is not None:
        cv2.drawMarker(img, _pt(esp), (255, 0, 255), cv2.MARKER_DIAMOND, 9 * s, 1 * s)
    txt = f"{step:4d} {cmd.label()}"
    cv2.putText(img, txt, (6, 16 * s), cv2.FONT_HERSHEY_SIMPLEX, 0.45 * s, (0, 0, 0), 3 * s, cv2.LINE_AA)
    cv2.putText(img, txt, (6, 16 * s), cv2.FONT_HERSHEY_SIMPLEX, 0.45 * s, (255, 255, 255), 1 * s, cv2.LINE_AA)
    return img


def episode_gif(res, path: Path, render_cfg: dict | None = None, max_frames: int = 60, fps: float = 8.0,
                seed: int = 0, size: int = 320) -> int:
    """Animated GIF of a recorded episode with overlays; returns the number of frames written."""
    import imageio.v2 as imageio

    tr = res.trajectory
    idx = np.unique(np.linspace(0, len(tr) - 1, min(max_frames, len(tr))).round().astype(int))
    render = _renderer(render_cfg or {})
    rng = np.random.default_rng(seed)
    frames = []
    for i in idx:
        s = tr[int(i)]
        scene = res.scene.with_pose(g.Pose(*s.joints))
        img = annotate(render(scene, rng), s.obs, s.command, s.esp, s.step)
        if img.shape[0] > size:
            import cv2

            img = cv2.resize(img, (size, size), interpolation=cv2.INTER_AREA)
        frames.append(img)
    write_with(path, lambda p: imageio.mimsave(p, frames, format="GIF", duration=1000.0 / fps, loop=0))
    return len(frames)


def pick_examples(rows: list[dict]) -> list[int]:
    """One floating and one retinal episode to plot: the first success of each kind (else the first)."""
    out = []
    for kind in ("floating", "retinal"):
        sel = [r for r in rows if r["kind"] == kind]
        ok = [r for r in sel if r["outcome"] == "success"]
        if ok or sel:
            out.append(int((ok or sel)[0]["episode"]))
    return out


def write_plots(out: Path, rows: list[dict], recorded: dict, ev, render_cfg: dict | None, seed: int) -> list[str]:
    """Fig. 7, Fig. 8 and the GIF into ``out`` as the eval config ``ev`` asks; ``recorded``: episode → its recorded
    rerun (:func:`plot_episodes` says which). Returns the names of the files written."""
    out = Path(out)
    examples, gif_k = plot_episodes(rows, ev)
    names = []
    if ev.plots:
        fig7_altitude(rows, out / "fig7_altitude.png")
        fig8_depth([recorded[k] for k in examples], out / "fig8_depth.png")
        names += ["fig7_altitude.png", "fig8_depth.png"]
    if gif_k is not None:
        episode_gif(recorded[gif_k], out / "episode.gif", render_cfg, ev.gif_max_frames, ev.gif_fps,
                    seed=int(seed) * 100_003 + gif_k, size=ev.gif_size)
        names.append("episode.gif")
    return names


def plot_episodes(rows: list[dict], ev) -> tuple[list[int], int | None]:
    """(the episodes Fig. 8 draws, the GIF's episode or None) for the eval config ``ev``."""
    examples = pick_examples(rows)
    gif_k = (ev.gif_episode if ev.gif_episode is not None else examples[0]) if ev.gif else None
    return (examples if ev.plots else []), gif_k
