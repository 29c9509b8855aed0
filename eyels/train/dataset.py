"""Dataset generation: seeded scenes with widely varied cannula poses → images, class maps,
metadata, and COCO / YOLO-seg exports. ``generate(cfg)`` is what ``data_gen/generate.py`` runs.

Frame k draws its scene and its render noise from ``eyels.scene.episode_rng(seed, k)``, so any
frame can be regenerated alone, a rerun resumes where a killed one stopped, and the same seed gives
byte-identical files.
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import asdict, dataclass, fields
from pathlib import Path

import numpy as np

from eyels import geometry as g
from eyels.render import objects as ob
from eyels.scene import Scene, SceneConfig, SceneError, sample_scene
from eyels.render.config import render_config_from
from eyels.scene import scene_config_from
from eyels.scene import episode_rng
from eyels.io import write_with
import eyels
from eyels.io import write_json, write_text
from eyels.outdir import LOCK, drop_stale_temporaries, folder_lock
from eyels.render import CLASS_NAMES, KEYPOINT_NAMES, Renderer, frame_meta
from eyels.render import CLASS_NAMES
from eyels.geometry import Camera, project, shadow_point, tip_position, Pose


@dataclass
class PoseSampling:
    """How dataset frames vary the cannula pose (config group ``poses`` in ``configs/generate.yaml``).

    With probability ``p_start_pose`` a frame keeps the scene sampler's start pose (its shadow is
    often outside the visible range); otherwise the tip is drawn inside the visible range at a
    clearance above the retina in ``clearance_mm`` (skewed towards the retina by ``clearance_skew``),
    and — except with probability ``p_free_shadow`` — so that the tip's shadow falls on the visible
    retina inside the light cone.
    """

    p_start_pose: float = 0.12
    p_free_shadow: float = 0.12
    tip_radius_mm: float = 5.2
    clearance_mm: tuple[float, float] = (0.08, 5.0)
    clearance_skew: float = 1.4
    min_light_distance_mm: float = 1.5
    min_shaft_clearance_mm: float = 0.05
    max_tries: int = 200

    def validate(self) -> "PoseSampling":
        lo, hi = self.clearance_mm
        for name in ("p_start_pose", "p_free_shadow"):
            v = getattr(self, name)
            if not (0.0 <= v <= 1.0):
                raise SceneError(f"poses.{name} = {v!r} is out of range: [0, 1]")
        if not (0.0 < self.tip_radius_mm <= g.VISIBLE_RADIUS_MM + 2):
            raise SceneError(f"poses.tip_radius_mm = {self.tip_radius_mm!r} is out of range: (0, 8] mm")
        if not (0.0 <= lo <= hi < 10.0):
            raise SceneError(f"poses.clearance_mm = {list(self.clearance_mm)!r} is out of range: 0 ≤ lo ≤ hi < 10 mm")
        if self.clearance_skew <= 0:
            raise SceneError(f"poses.clearance_skew = {self.clearance_skew!r} is out of range: > 0")
        return self


def pose_sampling_from(cfg) -> PoseSampling:
    if cfg is None:
        return PoseSampling().validate()
    d = dict(cfg)
    known = {f.name for f in fields(PoseSampling)}
    unknown = sorted(set(d) - known)
    if unknown:
        raise SceneError(f"unknown poses config key(s) {unknown}; allowed: {sorted(known)}")
    if "clearance_mm" in d:
        d["clearance_mm"] = tuple(float(v) for v in d["clearance_mm"])
    return PoseSampling(**d).validate()


def sample_frame_scene(rng: np.random.Generator, scene_cfg: SceneConfig, poses: PoseSampling | None = None,
                       texture_seed: int | None = None) -> Scene:
    """A dataset scene: ``sample_scene`` (light, trocar, Table II target) with a widely varied pose."""
    poses = poses or PoseSampling()
    sc = sample_scene(rng, scene_cfg, texture_seed=texture_seed)
    if rng.random() < poses.p_start_pose:
        return sc
    rcm = np.asarray(sc.rcm, float)
    L = sc.L
    lo, hi = poses.clearance_mm
    need_shadow = rng.random() >= poses.p_free_shadow
    lim = sc.visible_radius - 0.2
    for _ in range(poses.max_tries):
        rr = poses.tip_radius_mm * math.sqrt(rng.random())
        ang = rng.uniform(0.0, 2.0 * math.pi)
        x, y = rr * math.cos(ang), rr * math.sin(ang)
        clr = lo + (hi - lo) * rng.random() ** poses.clearance_skew
        tip = np.array([x, y, float(g.retina_z(x, y)) + clr])
        if np.linalg.norm(tip) >= g.EYE_RADIUS_MM - 0.05 or np.linalg.norm(tip - L) < poses.min_light_distance_mm:
            continue
        if g.shaft_clearance(rcm, tip) < poses.min_shaft_clearance_mm:
            continue
        # the shaft must not pass through the light probe's tip
        if g.segment_points_distance(rcm, tip, L[None])[0] < g.CANNULA_RADIUS_MM + 0.5:
            continue
        if need_shadow:
            s = g.shadow_point(L, tip)
            if s[2] >= 0 or s[0] ** 2 + s[1] ** 2 > lim**2 or not ob.in_cone(sc, s):
                continue
        return sc.with_pose(g.pose_from_tip(rcm, tip)).validated()
    return sc


# --------------------------------------------------------------------------- generation

FORMAT_VERSION = 1
#: YOLO class index = class id − 1 (YOLO has no background class)
YOLO_NAMES = ("cannula", "cannula_shadow", "target", "target_shadow")
_FINGERPRINT_IGNORE = ("num_frames", "out_dir", "progress", "overwrite")


def _plain(cfg) -> dict:
    try:
        from omegaconf import DictConfig, OmegaConf

        if isinstance(cfg, DictConfig):
            d = OmegaConf.to_container(cfg, resolve=True)
            d.pop("hydra", None)
            return d
    except ImportError:  # pragma: no cover
        pass
    return json.loads(json.dumps(dict(cfg)))


@dataclass
class GenerateSpec:
    """The resolved generation settings (from ``configs/generate.yaml`` or a plain mapping)."""

    num_frames: int
    image_size: int
    seed: int
    out_dir: Path
    scene: SceneConfig
    render: object  # RenderConfig
    poses: PoseSampling
    num_textures: int = 0
    val_fraction: float = 0.1
    progress: bool = True
    overwrite: bool = False
    raw: dict | None = None


def spec_from(cfg) -> GenerateSpec:
    """Validate a generation config; a wrong value fails here, naming the field and its range."""

    d = _plain(cfg)
    known = {"num_frames", "image_size", "seed", "out_dir", "scene", "render", "poses", "num_textures",
             "val_fraction", "progress", "overwrite"}
    unknown = sorted(set(d) - known)
    if unknown:
        raise SceneError(f"unknown generate config key(s) {unknown}; allowed: {sorted(known)}")

    def _int(name, lo):
        v = d.get(name)
        if not isinstance(v, int) or isinstance(v, bool) or v < lo:
            raise SceneError(f"{name} = {v!r} is out of range: an integer ≥ {lo}")
        return v

    num_frames = _int("num_frames", 0)
    size = _int("image_size", 64)
    if size > 4096:
        raise SceneError(f"image_size = {size} is out of range: an integer in [64, 4096]")
    seed = _int("seed", 0)
    num_textures = d.get("num_textures", 0) or 0
    if not isinstance(num_textures, int) or isinstance(num_textures, bool):
        raise SceneError(f"num_textures = {num_textures!r} is out of range: an integer ≥ 0")
    if num_textures < 0:
        raise SceneError(f"num_textures = {num_textures!r} is out of range: an integer ≥ 0 (0 = one eye per frame)")
    if d.get("out_dir") in (None, ""):
        raise SceneError("out_dir = None is out of range: a folder path")
    vf = float(d.get("val_fraction", 0.1))
    if not 0.0 < vf < 1.0:  # (NaN fails too)
        raise SceneError(f"val_fraction = {vf!r} is out of range: (0, 1) — a dataset needs frames to validate on")
    sc = dict(d.get("scene") or {})
    if sc.get("image_size", size) != size:
        raise SceneError(f"scene.image_size = {sc['image_size']!r} differs from image_size = {size}: set only image_size")
    sc["image_size"] = size
    rc = dict(d.get("render") or {})
    if rc.get("image_size") not in (None, size):
        raise SceneError(f"render.image_size = {rc['image_size']!r} differs from image_size = {size}")
    rc["image_size"] = size
    return GenerateSpec(num_frames=num_frames, image_size=size, seed=seed, out_dir=Path(str(d["out_dir"])),
                        scene=scene_config_from(sc), render=render_config_from(rc),
                        poses=pose_sampling_from(d.get("poses")), num_textures=num_textures, val_fraction=vf,
                        progress=bool(d.get("progress", True)), overwrite=bool(d.get("overwrite", False)), raw=d)


def _names(k: int) -> dict[str, str]:
    s = f"{k:06d}"
    return {"image": f"images/{s}.png", "mask": f"masks/{s}.png", "label": f"labels/{s}.txt",
            "meta": f"meta/{s}.json"}


def frame_done(out: Path, k: int) -> bool:
    """A frame is whole when its metadata (written last) and its image and mask exist."""
    n = _names(k)
    return all((out / n[x]).is_file() for x in ("meta", "image", "mask", "label"))


def frame_texture_seed(seed: int, k: int, num_textures: int) -> int | None:
    """The eye (texture seed) of frame k: None = drawn by the scene sampler (one eye per frame)."""
    if num_textures <= 0:
        return None
    return int(np.random.SeedSequence([int(seed), 31337, k % num_textures]).generate_state(1)[0] & 0x7FFFFFFF)


def render_frame(spec: GenerateSpec, renderer, k: int):
    """Scene and frame number k of a dataset (frame k uses ``episode_rng(seed, k)`` for both)."""

    rng = episode_rng(spec.seed, k)
    sc = sample_frame_scene(rng, spec.scene, spec.poses, texture_seed=frame_texture_seed(spec.seed, k,
                                                                                         spec.num_textures))
    return renderer.render(sc, rng)


def _write_png(path: Path, img: np.ndarray) -> None:
    import cv2


    def w(tmp):
        if not cv2.imwrite(str(tmp), img):
            raise OSError(f"could not write {path}")

    write_with(path, w)


def yolo_lines(mask: np.ndarray, min_area_px: float = 2.0, epsilon_px: float = 0.7) -> list[str]:
    """YOLO-seg label lines for a class map: one normalized polygon per connected region of each class
    (outer outlines, simplified to within ``epsilon_px``; YOLO polygons have no holes)."""
    import cv2

    h, w = mask.shape
    lines = []
    for cls in range(1, len(YOLO_NAMES) + 1):
        bm = (mask == cls).astype(np.uint8)
        if not bm.any():
            continue
        cnts, _ = cv2.findContours(bm, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        for c in cnts:
            if cv2.contourArea(c) < min_area_px and len(c) < 3:
                continue
            if epsilon_px > 0 and len(c) > 8:
                c = cv2.approxPolyDP(c, epsilon_px, True)
            c = c.reshape(-1, 2).astype(float)
            if len(c) < 3:
                continue
            xy = np.stack([(c[:, 0] + 0.5) / w, (c[:, 1] + 0.5) / h], 1).clip(0.0, 1.0)
            lines.append(" ".join([str(cls - 1)] + [f"{v:.6f}" for v in xy.reshape(-1)]))
    return lines


def coco_annotations(mask: np.ndarray, image_id: int, start_id: int) -> list[dict]:
    """COCO instance annotations (one per class present, exact RLE) for a class map."""
    from pycocotools import mask as mu

    anns = []
    for cls in range(1, len(YOLO_NAMES) + 1):
        bm = mask == cls
        if not bm.any():
            continue
        rle = mu.encode(np.asfortranarray(bm.astype(np.uint8)))
        area = float(mu.area(rle))
        bbox = [float(v) for v in mu.toBbox(rle)]
        rle["counts"] = rle["counts"].decode("ascii")
        anns.append({"id": start_id + len(anns), "image_id": int(image_id), "category_id": cls,
                     "segmentation": rle, "area": area, "bbox": bbox, "iscrowd": 0})
    return anns


def _fingerprint(d: dict) -> str:
    core = {k: v for k, v in d.items() if k not in _FINGERPRINT_IGNORE}
    return json.dumps(core, sort_keys=True)


def generate(cfg) -> Path:
    """Write (or complete) a labeled dataset; returns its folder (held locked: one writer). See the module
    docstring."""
    spec = spec_from(cfg)
    out = spec.out_dir
    if out.exists() and not out.is_dir():
        raise SceneError(f"out_dir = {str(out)!r} is a file, not a folder: choose another out_dir")
    man_path = out / "manifest.json"
    if out.is_dir() and not man_path.is_file() and any(p.name != LOCK for p in out.iterdir()):
        raise SceneError(f"out_dir = {str(out)!r} is not empty and holds no EyeLS dataset (no manifest.json): "
                         "generate writes into an empty folder or one of its own datasets; choose another out_dir")
    out.mkdir(parents=True, exist_ok=True)
    with folder_lock(out):
        return _generate(spec, out, man_path)


#: the files a dataset holds in images/, masks/, labels/ and meta/ (frame k's): only these are ever deleted
_FRAME_FILE = re.compile(r"^\d{6}\.(png|txt|json)$")


def _generate(spec: GenerateSpec, out: Path, man_path: Path) -> Path:
    import cv2
    from tqdm import tqdm

    for sub in ("images", "masks", "labels", "meta"):
        (out / sub).mkdir(exist_ok=True)
    fp = _fingerprint(spec.raw)
    if man_path.is_file() and not spec.overwrite:
        old = json.loads(man_path.read_text())
        if old.get("fingerprint") != fp:
            raise SceneError(f"out_dir = {str(out)!r} holds a dataset made with another config "
                             f"(see {man_path}); use another out_dir or overwrite=true")
    if spec.overwrite:
        for sub in ("images", "masks", "labels", "meta"):
            for p in (out / sub).iterdir():
                if p.is_file() and _FRAME_FILE.match(p.name):
                    p.unlink()
    drop_stale_temporaries(out)  # leftovers of a killed run (atomic writes leave only these temporaries)
    manifest = {
        "format": FORMAT_VERSION,
        "eyels_version": eyels.__version__,
        "seed": spec.seed,
        "num_frames": spec.num_frames,
        "image_size": spec.image_size,
        "classes": list(CLASS_NAMES),
        "keypoints": list(KEYPOINT_NAMES),
        "rng": "frame k: rng = eyels.scene.episode_rng(seed, k); scene = eyels.train.dataset.sample_frame_scene(rng, ...)"
               "; frame = Renderer(render).render(scene, rng)",
        "config": spec.raw,
        "scene_config": asdict(spec.scene),
        "render_config": asdict(spec.render),
        "pose_sampling": asdict(spec.poses),
        "fingerprint": fp,
        "status": "running",
    }
    write_json(man_path, manifest)

    todo = [k for k in range(spec.num_frames) if not frame_done(out, k)]
    if spec.num_textures > 0:  # render one eye's frames together so its static layers stay cached
        todo.sort(key=lambda k: (k % spec.num_textures, k))
    renderer = Renderer(spec.render) if todo else None
    bar = tqdm(total=spec.num_frames, initial=spec.num_frames - len(todo), desc=f"frames → {out}",
               disable=not spec.progress, unit="frame")
    for k in todo:
        f = render_frame(spec, renderer, k)
        n = _names(k)
        _write_png(out / n["image"], cv2.cvtColor(f.image, cv2.COLOR_RGB2BGR))
        _write_png(out / n["mask"], f.mask)
        write_text(out / n["label"], "\n".join(yolo_lines(f.mask)) + ("\n" if f.mask.any() else ""))
        rec = {"index": k, **frame_meta(f, n["image"], n["mask"]), "label": n["label"]}
        write_json(out / n["meta"], rec, indent=None)
        bar.update(1)
    bar.close()
    export(out, spec.num_frames, spec.val_fraction, spec.seed)
    manifest["status"] = "complete"
    write_json(man_path, manifest)
    return out


def export(out: Path, num_frames: int, val_fraction: float = 0.1, seed: int = 0) -> None:
    """Assemble ``meta.jsonl``, ``coco.json``, the YOLO split lists and ``dataset.yaml`` from the frames."""
    import cv2


    recs = [json.loads((out / _names(k)["meta"]).read_text()) for k in range(num_frames)]
    write_text(out / "meta.jsonl", "".join(json.dumps(r) + "\n" for r in recs))
    images, anns = [], []
    for r in recs:
        m = cv2.imread(str(out / r["mask"]), cv2.IMREAD_UNCHANGED)
        h, w = m.shape
        images.append({"id": int(r["index"]), "file_name": r["image"], "width": int(w), "height": int(h),
                       "mask_file": r["mask"], "target_kind": r["target"]["kind"]})
        anns.extend(coco_annotations(m, int(r["index"]), len(anns) + 1))
    coco = {
        "info": {"description": "EyeLS procedural microscope frames", "version": str(FORMAT_VERSION)},
        "licenses": [],
        "images": images,
        "annotations": anns,
        "categories": [{"id": i, "name": CLASS_NAMES[i], "supercategory": "eyels"} for i in range(1, 5)],
    }
    write_json(out / "coco.json", coco, indent=None)
    # YOLO-seg: split lists (paths relative to the list file) and the dataset YAML
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 555]))
    is_val = rng.random(num_frames) < val_fraction
    if num_frames > 1 and val_fraction > 0 and not is_val.any():
        is_val[-1] = True
    train = [f"./{r['image']}" for r, v in zip(recs, is_val) if not v]
    val = [f"./{r['image']}" for r, v in zip(recs, is_val) if v]
    write_text(out / "train.txt", "".join(p + "\n" for p in train))
    write_text(out / "val.txt", "".join(p + "\n" for p in val))
    names = "".join(f"  {i}: {n}\n" for i, n in enumerate(YOLO_NAMES))
    write_text(out / "dataset.yaml",
               "# YOLO-seg dataset (Ultralytics): labels/ beside images/, class = EyeLS class id - 1\n"
               "# no `path:` key, so the folder of this file is the dataset root\n"
               f"train: train.txt\nval: val.txt\nnc: {len(YOLO_NAMES)}\nnames:\n{names}")


def load_meta(folder: str | Path) -> list[dict]:
    """The per-frame metadata records of a dataset folder (``meta.jsonl``, else ``meta/*.json``)."""
    folder = Path(folder)
    p = folder / "meta.jsonl"
    if p.is_file():
        return [json.loads(line) for line in p.read_text().splitlines() if line.strip()]
    return [json.loads(q.read_text()) for q in sorted((folder / "meta").glob("*.json"))]


def keypoint_errors(rec: dict) -> dict[str, float]:
    """Distance (px) between each recorded keypoint and the one recomputed from the recorded scene,
    independently of the renderer: exact projections of tip, shadow(tip), target, its shadow, light, trocar."""

    cam = Camera(**rec["camera"])
    L = np.asarray(rec["light"], float)
    rcm = np.asarray(rec["rcm"], float)
    tip = tip_position(rcm, Pose(**rec["pose"]))
    t = np.asarray(rec["target"]["xyz"], float)
    ts = t if rec["target"]["kind"] == "retinal" else shadow_point(L, t, rec.get("eye_radius", g.EYE_RADIUS_MM))
    pts = {"cannula_tip": tip, "cannula_shadow_tip": shadow_point(L, tip, rec.get("eye_radius", g.EYE_RADIUS_MM)),
           "target": t, "target_shadow": ts, "light_tip": L, "trocar": rcm}
    return {k: float(np.linalg.norm(project(cam, p) - np.asarray(rec["keypoints"][k]["xy"], float)))
            for k, p in pts.items()}
