"""`mitsuface refine`: alignment → surrogate textures → geometry refinement, as a resumable run (§4.1–4.4).

One job, in stages, each written to the run folder ``RUN`` atomically (built in
``RUN/.partial-<stage>/`` and renamed) and then recorded in ``RUN/stages.json``:

* ``align``       :func:`mitsuface.pipeline.align_capture` (§4.1): per-view poses, landmarks,
                  segmentations Seg(I^R), SH lighting, and the template fitted to the landmarks
                  by its identity basis (``identity.json``).
* ``start``       the start geometry v⁰ = template + identity weights (``mesh.ply``/``.obj``),
                  and its self-intersecting triangle pairs (the template has some).
* ``prepare_k``   for the views of outer iteration k (§4.4: k = 0 the front view only, then all
                  views): camera (k > 0: re-aligned on v^k by the sliding landmark refinement with
                  that view's texture from the previous iteration), Seg(I^{S,k}) of v^k, the flow
                  f^k = ``compute_flow(Seg(I^R), Seg(I^{S,k}))``, the warped photo I^W = η(I^R, f^k)
                  and its projection into the view's surrogate texture T^k (§4.2); with
                  [run] resegment_deg, first Seg(I^R) of a view without landmarks made again
                  when its camera has turned since it was made (``<view>_seg_photo.png``).
* ``refine_k``    :func:`mitsuface.refine_geometry.refine_views` from v^k with every prepared view
                  (E = Σ_views [w L_photo + w L_sem^k (+ w L_xview^k, :mod:`mitsuface.cross_view`)]
                  + w L_edge + w L_laplace): the mesh v^{k+1}
                  (PLY, OBJ with UVs), the losses per iteration, renders beside the photos, and the
                  mesh-validity counts (:mod:`mitsuface.mesh_validity`). With [weights]
                  camera_lr > 0 the extrinsics of every view but the front one are refined
                  jointly (§4.4); ``refine_k/cameras/<view>.json`` (full-size) are the cameras
                  after it (the prepared ones when camera_lr = 0) and the start of
                  ``prepare_{k+1}`` (re-alignment, flow, texture); ``history.json``
                  ``camera_correction`` the per-view correction (rotation °, translation mm).
* ``report``      ``log.json`` (config, losses and seconds per iteration, peak memory, validity)
                  and ``summary.json``.

Images: the photos are resized so their long side is ``size`` px for the flow, the projection
and the refinement (cameras scaled to match, :func:`scale_camera`); the alignment runs on the full
photos. L_photo's background B is the photo segmentation's background class (hair and body merged
into it, §4.4). A killed run continues with ``resume=True`` from the last finished stage; a
finished stage is never recomputed or overwritten, and the config must be the run's own.
"""
from __future__ import annotations

import json
import os
import resource
import shutil
import sys
import time
import tomllib
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path

import numpy as np

from mitsuface.camera import Camera
from mitsuface.errors import InputError
from mitsuface.types import Mesh

DEFAULT_CONFIG = Path(__file__).resolve().parents[1] / "scenes" / "refine.toml"
#: [weights] keys (paper names) → :class:`mitsuface.refine_geometry.Weights` fields.
PAPER_WEIGHTS = {"L_photo": "photo", "L_sem": "sem", "L_edge": "edge", "L_laplace": "laplace"}


@dataclass(frozen=True)
class RefineConfig:
    """Stage config (``scenes/refine.toml``; tables [run], [weights], [align], [ablation]).

    outer: outer iterations (§4.4); iters: Adam steps per outer iteration; size: long side (px)
    of the images the refinement uses; spp: samples per pixel of the differentiable renders;
    texture_size: T of the surrogate textures (T × T); views: names of the capture's views to use
    (those the alignment could not place are dropped with a message); front: the front view;
    realign_iters: sliding re-alignment steps per view between outer iterations (0 = keep the
    cameras); sem_band_px: L_sem samples only the pixels within this distance of a boundary of
    Seg(I^{S,k}) (:func:`~mitsuface.refine_geometry.boundary_band`; 0 = every covered face pixel);
    sem_exclude: template region names (e.g. ``["ears"]``) whose pixels in the render of v^k L_sem
    does not sample (:func:`~mitsuface.refine_geometry.sem_mask`; the band and the exclusion are
    recomputed on v^k in every outer iteration); sem_edges: the Seg(I^{S,k}) boundaries L_sem
    samples near — "all", "no_label" (not the chin/neck and hairline label edges) or "contour"
    (only the occluding contour; :func:`~mitsuface.refine_geometry.sem_mask`); sem_flow: the flow
    L_sem pulls its samples by, "full", "normal" (only its component across the occluding
    contour, :func:`~mitsuface.refine_geometry.contour_normal_flow`), "distance" (no label
    flow: the offset between the photo's and the render's silhouettes along the photo's normal,
    :func:`~mitsuface.refine_geometry.contour_distance_flow`) or "gated" (f, less the samples
    it moves much further than the photo silhouette is,
    :func:`~mitsuface.refine_geometry.contour_flow_gate`); sem_outer: the outer iterations k
    (0-based) whose refinement has L_sem^k (empty = every one); resegment_deg: in each prepare_k,
    the photo segmentation Seg(I^R) of a view without landmarks (a profile, segmented from its
    prior render, :func:`mitsuface.segment_face.segment_face`) is made again from the render of
    v^k at the current camera when that camera has turned by more than this many degrees,
    relative to the front camera, since Seg(I^R) was made (:func:`resegment_turn`,
    :func:`resegment_photo`; ``prepare_k/<view>_seg_photo.png``, used from then on; 0 = never);
    resegment_guard: keep that new Seg(I^R) only when the flow f^k explains it at least as well as
    the old one (:func:`flow_iou`: mean class IoU of the warped photo segmentation against
    Seg(I^{S,k}), new ≥ old; a rejected one is written as ``<view>_seg_photo_rejected.png`` and
    tried again in the next prepare_k; ``<view>_seg_photo.json`` has both values);
    xview_min_samples: in the start bundle, a view (not the front) whose L_xview pairs at its
    aligned camera have fewer samples than this in all (both directions, every pair it is in) is
    left out of the refinement: no other view confirms that camera (:func:`settle_cameras`,
    ``bundle/bundle.json`` ``"left_out"``; 0 = never);
    xview_exclude:
    template region names whose faces L_xview does not sample in the refinement (the bundle
    adjustment still uses them; ``["ears"]`` measured on seeds 37, 43, 44: the ears of seed 43
    1.53 → 1.23 mm, still not below the landmark-fitted start, seed 37's ears and seed 44's
    cheeks higher, ``benchmarks/results/refine_dev_ears_head.json``; off in every shipped config);
    stiff_regions / stiff_factor: template regions whose vertices weigh ``stiff_factor`` in
    L_laplace (a stiffer displacement there: it may still move and turn, not bend;
    :func:`stiff_weight`; ``["ears"]`` × 10 measured on seeds 62 / 65: ears 1.01 → 1.06, 0.81 →
    0.88 mm, ``benchmarks/results/refine_stiff_ears.json``; off in every shipped config);
    start: v⁰, "identity" (the template with the alignment's identity weights, the landmark-fitted
    head) or "structure" (the alignment's ``head.ply``, that head moved onto its bundle's
    triangulated structure, :mod:`mitsuface.structure_fit`; ``start/landmark_fitted.ply`` keeps
    the identity head);
    front_first: outer iteration 0 with the front view only (§4.4; False = all views from the
    start); resolve_intersections: after every refine_k, move the internal parts (eyeballs,
    teeth, tongue, mouth bag) rigidly with the skin around them until v^{k+1} has no
    self-intersecting triangle pair v⁰ lacks and no flipped triangle
    (:func:`mitsuface.resolve_intersections.resolve_intersections`; its counts before and after
    go to ``history.json`` as ``repair``); xview_pairs: the L_xview pairs "src->dst" (e.g.
    ``["front->left45"]``; empty = every neighbour pair of :data:`mitsuface.cross_view.PAIRS`;
    used only when [weights] xview > 0); xview_pnp: before the L_xview terms, re-place every
    other view's camera by PnP on the front view's L_xview correspondences (:func:`xview_pnp`;
    the cameras of L_xview's triangulation only); xview_bundle: after the start geometry, re-solve
    every camera by bundle adjustment on the L_xview correspondences among the used views and
    re-gauge them onto the aligned ones (:func:`mitsuface.xview_bundle.bundle_cameras`; stage
    ``bundle``, its poses replace the alignment's for every later stage; taken from the
    alignment's own ``bundle.json`` when that was the same computation, :func:`aligned_bundle`;
    off by default, on in
    ``scenes/refine_xview.toml``: lower on 12 of 20 runs of 512-px captures, much worse on one,
    and on 9 of 10 runs of 1024-px captures, README; in every later outer iteration k the
    cameras are re-solved the same way on v^k's correspondences, in place of the sliding
    re-alignment of ``realign_iters``, unless xview_rebundle = false); xview_regauge: how the
    bundle's cameras are put back onto the input ones — "similarity" (rotation, translation,
    scale; the default) or "translation" (translation and scale: the bundle's own orientation of
    the cameras against the mesh is kept; :func:`mitsuface.xview_bundle.regauge`; measured,
    README: better cameras and meshes where the alignment is bad, worse where it is good, no
    better over twenty subjects), "average" (half the similarity's rotation: half way between the
    aligned cameras' mean orientation and the bundle's own) or "auto" (per bundle: the similarity
    unless its rotation, the disagreement between the aligned cameras and the bundle's
    orientation, exceeds :data:`mitsuface.xview_bundle.AUTO_REGAUGE_DEG`, then translation and
    scale; the mode used goes to ``bundle.json`` / ``prepare.json``; neither measured better on
    the mesh, README "Which re-gauge, per capture") or "robust" (the similarity, fitted without
    an aligned camera that alone turns it by more than
    :data:`mitsuface.xview_bundle.ROBUST_DROP_DEG`: one badly aligned view no longer turns every
    camera; ``robust_dropped`` in ``bundle.json``), "icp" (robust, then the cameras moved so that
    the bundle's triangulated structure lies on the mesh by ICP; drifted on one subject) or
    "icp_average" (half that ICP map: the preset's since session 21;
    :func:`mitsuface.xview_bundle.icp_regauge`); xview_bundle_size: the long side (px) of the
    photos whose cross-view flow the bundle adjustments use (0 = ``size``, the refinement's;
    the projected texture scales with it, the reprojection σ too, so only the flow's resolution
    changes; at most the photos' own size; :func:`rebundle_cameras`); xview_bundle_rounds: how
    many times each of those bundle adjustments is repeated, the cross-view flow recomputed with
    the previous round's cameras (:func:`settle_cameras`; stops early once the cameras settle;
    1 = once); xview_rebundle_rounds: the rounds of the re-bundles of the later outer iterations
    k ≥ 1 (0 = xview_bundle_rounds; their cameras start from the previous iteration's settled
    ones); xview_size: the same for
    the L_xview terms of every refine_k (0 = ``size``; at most the photos' own size): their flow
    and triangulation run on the photos at this size, every (xview_size / size × 2)-th row and
    column a sample, the px weights converted to the refinement's px (:func:`_with_xview`,
    :func:`rescale_pairs`; both 1024 in ``scenes/refine_xview.toml``: fresh seeds 57–61 −42.9 %
    against −24.8 % at 512, README); xview_relight: re-light each projected photo
    from its view's SH lighting (``align/lighting.json``) to the destination view's before the
    L_xview flow (:func:`mitsuface.cross_view.relight_ratio`); xview_flow: the DIS settings of
    that flow (:data:`mitsuface.cross_view.FLOW_SETTINGS`); xview_mask: the masks of its local
    contrast images (:data:`mitsuface.cross_view.CONTRAST_MASKS`); regularize_to: the mesh L_edge and L_laplace
    compare v with in outer iteration k — "outer" = v^k, the mesh that iteration starts from (each outer
    iteration may deform the head as far again), "start" = v⁰, the landmark-fitted start (the
    regularizers bound the total deformation); weights: {Weights field: value} (from the paper names L_photo, L_sem, L_edge,
    L_laplace, plus lr and the other :class:`~mitsuface.refine_geometry.Weights` fields);
    warp / sem / front_only: ablation switches (no warp: textures from the unwarped photos;
    no L_sem; every outer iteration with the front view only).
    """

    outer: int = 3
    iters: int = 40
    size: int = 512
    spp: int = 8
    texture_size: int = 1024
    views: tuple = ("front", "left45", "right45", "left90", "right90")
    front: str = "front"
    seed: int = 0
    template: str = "makehuman"
    render_spp: int = 16
    realign_iters: int = 2
    dense_align: bool = True
    sem_band_px: float = 0.0
    sem_exclude: tuple = ()
    sem_edges: str = "all"
    sem_flow: str = "full"
    sem_outer: tuple = ()
    resegment_deg: float = 0.0
    resegment_guard: bool = False
    xview_min_samples: int = 0
    xview_exclude: tuple = ()
    stiff_regions: tuple = ()
    stiff_factor: float = 10.0
    xview_pairs: tuple = ()
    xview_pnp: bool = False
    xview_bundle: bool = False
    xview_rebundle: bool = True
    xview_regauge: str = "similarity"
    xview_bundle_size: int = 0
    xview_bundle_rounds: int = 1
    xview_rebundle_rounds: int = 0
    xview_size: int = 0
    xview_relight: bool = False
    xview_flow: str = "medium"
    xview_mask: str = "own"
    front_first: bool = True
    resolve_intersections: bool = True
    regularize_to: str = "outer"
    start: str = "identity"
    weights: dict = field(default_factory=dict)
    warp: bool = True
    sem: bool = True
    front_only: bool = False

    def to_json(self) -> dict:
        d = asdict(self)
        d["views"] = list(self.views)
        d["sem_exclude"] = list(self.sem_exclude)
        d["sem_outer"] = list(self.sem_outer)
        d["xview_exclude"] = list(self.xview_exclude)
        d["stiff_regions"] = list(self.stiff_regions)
        d["xview_pairs"] = list(self.xview_pairs)
        return d


_TABLES = {
    "run": {"outer": int, "iters": int, "size": int, "spp": int, "texture_size": int,
            "views": list, "front": str, "seed": int, "template": str, "render_spp": int,
            "sem_band_px": float, "sem_exclude": list, "xview_exclude": list, "sem_edges": str,
            "sem_flow": str, "sem_outer": list, "resegment_deg": float, "resegment_guard": bool,
            "xview_min_samples": int,
            "stiff_regions": list, "stiff_factor": float,
            "xview_pairs": list, "xview_pnp": bool, "xview_bundle": bool, "xview_rebundle": bool,
            "xview_regauge": str, "xview_bundle_size": int, "xview_bundle_rounds": int,
            "xview_rebundle_rounds": int, "xview_size": int,
            "xview_relight": bool,
            "xview_flow": str, "xview_mask": str, "front_first": bool,
            "resolve_intersections": bool, "regularize_to": str, "start": str},
    "align": {"realign_iters": int, "dense_align": bool},
    "ablation": {"warp": bool, "sem": bool, "front_only": bool},
}


def _weight_fields() -> dict:
    from mitsuface.refine_geometry import Weights
    return {f.name: f.type for f in fields(Weights)}


def load_config(path=None, **overrides) -> RefineConfig:
    """Parse a stage config TOML (default ``scenes/refine.toml``) into :class:`RefineConfig`.

    ``overrides`` (e.g. ``outer=2``) replace [run] / [align] / [ablation] values (None = keep).
    Unknown tables or keys, wrong types and out-of-range values raise InputError naming the file.
    """
    path = Path(path) if path is not None else DEFAULT_CONFIG
    if not path.is_file():
        raise InputError(f"--config '{path}': file not found")
    try:
        data = tomllib.loads(path.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise InputError(f"--config '{path}': not valid TOML ({exc})") from None
    kw, wf = {}, _weight_fields()
    for table, body in data.items():
        if table == "weights":
            if not isinstance(body, dict):
                raise InputError(f"--config '{path}': [weights] must be a table")
            w = {}
            for k, v in body.items():
                name = PAPER_WEIGHTS.get(k, k if k not in PAPER_WEIGHTS.values() else None)
                if name not in wf:
                    raise InputError(f"--config '{path}': unknown key 'weights.{k}' (known: "
                                     f"{', '.join(list(PAPER_WEIGHTS) + [n for n in wf if n not in PAPER_WEIGHTS.values()])})")
                if isinstance(v, bool) != (wf[name] in (bool, "bool")) or not isinstance(v, (int, float)):
                    raise InputError(f"--config '{path}': 'weights.{k}' has the wrong type ({v!r})")
                if not isinstance(v, bool) and not (np.isfinite(v) and v >= 0):
                    raise InputError(f"--config '{path}': 'weights.{k}' must be finite and >= 0, got {v}")
                if name == "lr_final" and not 0 < v <= 1 or name == "lr_decay_from" and not v < 1:
                    raise InputError(f"--config '{path}': 'weights.{k}' must be in "
                                     f"{'(0, 1]' if name == 'lr_final' else '[0, 1)'}, got {v}")
                w[name] = v
            kw["weights"] = w
            continue
        if table not in _TABLES or not isinstance(body, dict):
            raise InputError(f"--config '{path}': unknown table [{table}] (known: "
                             f"{', '.join(list(_TABLES) + ['weights'])})")
        for k, v in body.items():
            typ = _TABLES[table].get(k)
            if typ is None:
                raise InputError(f"--config '{path}': unknown key '{table}.{k}' (known: "
                                 f"{', '.join(_TABLES[table])})")
            if typ is float and type(v) is int:
                v = float(v)
            if type(v) is not typ:
                raise InputError(f"--config '{path}': '{table}.{k}' must be {typ.__name__}, got {v!r}")
            kw[k] = tuple(v) if typ is list else v
    kw.update({k: v for k, v in overrides.items() if v is not None})
    cfg = RefineConfig(**kw)
    _check_config(cfg, path)
    return cfg


def _check_config(c: RefineConfig, path) -> None:
    where = f"--config '{path}'"
    for name, lo in (("outer", 1), ("iters", 0), ("size", 32), ("spp", 1), ("texture_size", 16),
                     ("render_spp", 1), ("realign_iters", 0), ("sem_band_px", 0), ("resegment_deg", 0),
                     ("xview_min_samples", 0),
                     ("xview_bundle_size", 0), ("xview_size", 0), ("xview_bundle_rounds", 1),
                     ("xview_rebundle_rounds", 0)):
        if getattr(c, name) < lo:
            raise InputError(f"{where}: {name} must be >= {lo}, got {getattr(c, name)}")
    if max(c.size, c.texture_size, c.xview_bundle_size, c.xview_size) > 8192:
        raise InputError(f"{where}: size, texture_size, xview_bundle_size and xview_size must be <= 8192")
    for name in ("xview_bundle_size", "xview_size"):
        if 0 < getattr(c, name) < 32:
            raise InputError(f"{where}: {name} must be 0 (the refinement size) or >= 32, "
                             f"got {getattr(c, name)}")
    if c.xview_size and c.xview_pnp:
        raise InputError(f"{where}: xview_size and xview_pnp cannot be combined")
    if not c.views or not all(isinstance(v, str) and v for v in c.views):
        raise InputError(f"{where}: views must be a non-empty list of view names")
    for name in ("sem_exclude", "xview_exclude", "stiff_regions"):
        if not all(isinstance(v, str) and v for v in getattr(c, name)):
            raise InputError(f"{where}: {name} must be a list of template region names")
    if not (np.isfinite(c.stiff_factor) and c.stiff_factor > 0):
        raise InputError(f"{where}: stiff_factor must be a finite number > 0, got {c.stiff_factor}")
    bad = [x for x in c.xview_pairs if not isinstance(x, str) or len(x.split("->")) != 2
           or not all(v in c.views for v in x.split("->"))]
    if bad:
        raise InputError(f"{where}: xview_pairs must be \"src->dst\" pairs of views, got {bad}")
    if not all(type(k) is int and 0 <= k < c.outer for k in c.sem_outer):
        raise InputError(f"{where}: sem_outer must list outer iterations in 0..{c.outer - 1}, "
                         f"got {list(c.sem_outer)}")
    if c.front not in c.views:
        raise InputError(f"{where}: front view '{c.front}' is not in views {list(c.views)}")
    from mitsuface.refine_geometry import SEM_EDGES, SEM_FLOWS
    if c.sem_edges not in SEM_EDGES:
        raise InputError(f"{where}: sem_edges must be one of {', '.join(SEM_EDGES)}, got {c.sem_edges!r}")
    if c.sem_flow not in SEM_FLOWS:
        raise InputError(f"{where}: sem_flow must be one of {', '.join(SEM_FLOWS)}, got {c.sem_flow!r}")
    if c.sem_flow in ("normal", "distance", "gated") and c.sem_edges != "contour":
        raise InputError(f"{where}: sem_flow = \"{c.sem_flow}\" needs sem_edges = \"contour\" (it "
                         f"is the occluding contour's), got sem_edges = {c.sem_edges!r}")
    from mitsuface.cross_view import CONTRAST_MASKS, FLOW_SETTINGS
    from mitsuface.xview_bundle import REGAUGE_MODES
    if c.xview_regauge not in REGAUGE_MODES:
        raise InputError(f"{where}: xview_regauge must be one of {', '.join(REGAUGE_MODES)}, "
                         f"got {c.xview_regauge!r}")
    if c.xview_flow not in FLOW_SETTINGS:
        raise InputError(f"{where}: xview_flow must be one of {', '.join(FLOW_SETTINGS)}, "
                         f"got {c.xview_flow!r}")
    if c.xview_mask not in CONTRAST_MASKS:
        raise InputError(f"{where}: xview_mask must be one of {', '.join(CONTRAST_MASKS)}, "
                         f"got {c.xview_mask!r}")
    if c.start not in ("identity", "structure"):
        raise InputError(f"{where}: start must be \"identity\" or \"structure\", got {c.start!r}")
    if c.regularize_to not in ("outer", "start"):
        raise InputError(f"{where}: regularize_to must be \"outer\" or \"start\", got {c.regularize_to!r}")


def _same_weights(a, b) -> bool:
    """Two [weights] dicts mean the same :class:`~mitsuface.refine_geometry.Weights`."""
    from mitsuface.refine_geometry import Weights
    try:
        return Weights(**(a or {})) == Weights(**(b or {}))
    except TypeError:
        return False


def weights_of(c: RefineConfig):
    """The :class:`~mitsuface.refine_geometry.Weights` of a config (defaults for missing keys)."""
    from mitsuface.refine_geometry import Weights
    return Weights(**c.weights)


# ------------------------------------------------------------------------------ small helpers
def scale_camera(camera: Camera, size: int) -> Camera:
    """``camera`` for the image resized so its long side is ``size`` px (pixel centres kept:
    c' = (c + 0.5)·s − 0.5, f' = f·s, s = new width / old width)."""
    s0 = size / max(camera.width, camera.height)
    w, h = max(1, round(camera.width * s0)), max(1, round(camera.height * s0))
    sx, sy = w / camera.width, h / camera.height
    K = camera.K.copy()
    K[0, 0] *= sx
    K[1, 1] *= sx  # square pixels stay square (fx == fy for Mitsuba)
    K[0, 2] = (camera.cx + 0.5) * sx - 0.5
    K[1, 2] = (camera.cy + 0.5) * sy - 0.5
    return Camera(K, w, h, camera.R, camera.t)


def peak_rss_mib() -> float:
    """Peak resident memory of this process so far (MiB; ``ru_maxrss``, KiB on Linux)."""
    return round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0, 1)


def _json_atomic(path: Path, obj) -> None:
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    tmp.write_text(json.dumps(obj, indent=1))
    os.replace(tmp, path)


def _mesh_files(mesh: Mesh, folder: Path) -> None:
    from mitsuface.synth import write_mesh_files
    write_mesh_files(mesh, folder, "mesh")
    np.save(folder / "vertices.npy", mesh.vertices.astype(np.float32))


def _labels_png(path: Path, labels: np.ndarray) -> None:
    import cv2
    if not cv2.imwrite(str(path), np.asarray(labels, np.uint8)):
        raise OSError(f"cannot write '{path}'")


class _Run:
    """The run folder: ``stages.json`` bookkeeping and atomic stage folders."""

    def __init__(self, out: Path, capture: Path, config: RefineConfig, resume: bool):
        self.out, self.marker = out, out / "stages.json"
        meta = {"capture": str(capture), "config": config.to_json()}
        if out.exists() and not out.is_dir():
            raise InputError(f"--out '{out}': exists and is not a folder")
        nonempty = out.is_dir() and any(out.iterdir())
        if nonempty and not resume:
            raise InputError(f"--out '{out}': is not empty; pass --resume to continue a refine "
                             f"run there (nothing is overwritten)")
        if nonempty and not self.marker.is_file():
            raise InputError(f"--out '{out}': not a refine run (no stages.json); nothing was touched")
        if self.marker.is_file():
            try:
                self.state = json.loads(self.marker.read_text())
                old = self.state["config"]
            except (ValueError, KeyError) as exc:
                raise InputError(f"'{self.marker}': corrupt ({exc})") from None
            new = meta["config"]
            default = RefineConfig().to_json()  # keys added since the run: their defaults match
            diff = sorted(k for k in set(old) | set(meta["config"])
                          if old.get(k, default.get(k)) != meta["config"].get(k)
                          and not (k == "weights" and _same_weights(old.get(k), new.get(k))))
            if diff:
                raise InputError(f"--out '{out}': the run was made with another config "
                                 f"({', '.join(f'{k}: {old.get(k)} vs {new.get(k)}' for k in diff)}); "
                                 f"use a new --out")
        else:
            out.mkdir(parents=True, exist_ok=True)
            self.state = {**meta, "finished": [], "seconds": {}, "peak_rss_mib": {}}
            _json_atomic(self.marker, self.state)
        for p in out.glob(".partial-*"):  # a killed stage: start it again (align resumes itself)
            if p.name != ".partial-align" and p.is_dir():
                shutil.rmtree(p)

    def done(self, stage: str) -> bool:
        return stage in self.state["finished"]

    def partial(self, stage: str) -> Path:
        p = self.out / f".partial-{stage}"
        p.mkdir(exist_ok=True)
        return p

    def finish(self, stage: str, seconds: float, folder: bool = True) -> None:
        if folder:
            os.replace(self.out / f".partial-{stage}", self.out / stage)
        self.state["finished"].append(stage)
        self.state["seconds"][stage] = round(seconds, 2)
        self.state["peak_rss_mib"][stage] = peak_rss_mib()
        _json_atomic(self.marker, self.state)


# ------------------------------------------------------------------------------ view data
@dataclass
class _Photo:
    """One aligned photo: name, full-size (H, W, 3) uint8 sRGB, Seg(I^R) (H, W) uint8, landmarks,
    and ``seg_turn``: the (3, 3) rotation R_view R_frontᵀ of the cameras Seg(I^R) was made with
    (its prior's pose; None when unknown), for :func:`resegment_turn`."""

    view: str
    rgb8: np.ndarray
    seg: np.ndarray
    landmarks: object
    seg_turn: np.ndarray | None = None


def _seg_camera(align_dir: Path, view: str) -> Camera | None:
    """The camera ``mitsuface align`` segmented ``view``'s photo with (the pose of the render
    that was its prior): the landmark pose kept before the bundle (``poses_landmarks/``) when the
    view joined it, else its pose."""
    for sub in ("poses_landmarks", "poses"):
        f = align_dir / sub / f"{view}.json"
        if f.is_file():
            return Camera.from_json(f.read_text())
    return None


def _turn(cam: Camera, front: Camera) -> np.ndarray:
    """(3, 3) rotation of ``cam`` relative to ``front`` (R_cam R_frontᵀ)."""
    return np.asarray(cam.R, np.float64) @ np.asarray(front.R, np.float64).T


def resegment_turn(photo: _Photo, cam: Camera, front: Camera) -> float | None:
    """Degrees the camera of ``photo`` has turned, relative to the front camera, since its
    Seg(I^R) was made (:attr:`_Photo.seg_turn`); None when that is unknown."""
    from mitsuface.align_rigid import rotation_angle_deg
    return None if photo.seg_turn is None else rotation_angle_deg(_turn(cam, front), photo.seg_turn)


def resegment_photo(t, mesh: Mesh, photo: _Photo, cam: Camera, front: Camera) -> _Photo:
    """Seg(I^R) of ``photo`` made again (:func:`mitsuface.segment_face.segment_face`, the prior
    path: the photo has no landmarks) with the render segmentation of ``mesh`` at the full-size
    camera ``cam`` as the prior, the way ``mitsuface align`` made it from the aligned pose; the
    returned photo's ``seg_turn`` is that of ``cam`` against ``front``."""
    from mitsuface.segment_face import segment_face, truth_to_seg
    from mitsuface.synth import label_map
    prior = truth_to_seg(label_map(t, mesh, cam), t.region_names)
    seg = segment_face(photo.rgb8, photo.landmarks, prior=prior)
    return replace(photo, seg=seg, seg_turn=_turn(cam, front))


def _load_photos(align_dir: Path, capture: Path, views) -> dict:
    import cv2
    from mitsuface.detect_landmarks import load_rgb8
    from mitsuface.project_photons import _photo_path
    from mitsuface.types import Landmarks
    out, fc = {}, _seg_camera(align_dir, "front")
    for v in views:
        if not (align_dir / "poses" / f"{v}.json").is_file():
            continue
        rgb = load_rgb8(_photo_path(capture, align_dir, v))
        segf = align_dir / "segmentation" / f"{v}_photo.png"
        seg = cv2.imread(str(segf), cv2.IMREAD_UNCHANGED) if segf.is_file() else None
        if seg is None or seg.shape != rgb.shape[:2]:
            raise InputError(f"'{segf}': photo segmentation missing or not {rgb.shape[1]}x{rgb.shape[0]}")
        lm = None
        lmf = align_dir / "landmarks" / f"{v}.json"
        if lmf.is_file():
            d = json.loads(lmf.read_text())
            lm = Landmarks(np.asarray(d["xy"], np.float64), np.asarray(d["z"], np.float64),
                           d["width"], d["height"], d.get("tracker", "mediapipe_face_landmarker_478"))
        sc = _seg_camera(align_dir, v)
        out[v] = _Photo(v, rgb, seg, lm, _turn(sc, fc) if sc is not None and fc is not None else None)
    return out


def _small(photo: _Photo, cam: Camera):
    """(photo (h, w, 3) float32 linear, Seg(I^R) (h, w) uint8) at the size of ``cam``."""
    import cv2
    from mitsuface.imageio import srgb_decode
    size = (cam.width, cam.height)
    rgb = photo.rgb8 if photo.rgb8.shape[1::-1] == size else \
        cv2.resize(photo.rgb8, size, interpolation=cv2.INTER_AREA)
    seg = photo.seg if photo.seg.shape[::-1] == size else \
        cv2.resize(photo.seg, size, interpolation=cv2.INTER_NEAREST)
    return srgb_decode(rgb.astype(np.float32) / 255.0).astype(np.float32), seg


def flow_iou(seg_photo: np.ndarray, seg_render: np.ndarray, f: np.ndarray) -> float:
    """How well the flow f (h, w, 2) px explains Seg(I^R) (h, w) uint8: the mean over classes of
    the IoU of Seg(I^R) warped by f against Seg(I^{S,k}) (h, w) uint8 (0 with no class)."""
    from mitsuface.project_photons import class_iou
    from mitsuface.warp_flow import warp_labels
    return float(np.mean(list(class_iou(warp_labels(seg_photo, f), seg_render).values()) or [0]))


def resegment_check(t, mesh: Mesh, old: _Photo, new: _Photo, cam_full: Camera,
                    cfg: RefineConfig) -> dict:
    """[run] resegment_guard: the flow f^k from each of two Seg(I^R) of one photo to the render
    segmentation Seg(I^{S,k}) of ``mesh`` at ``cam_full`` scaled to ``cfg.size``, and
    :func:`flow_iou` of each. Returns {"flow_iou_old", "flow_iou_new", "kept": new ≥ old}."""
    from mitsuface.project_photons import render_segmentation
    from mitsuface.warp_flow import compute_flow
    cam = scale_camera(cam_full, cfg.size)
    seg_render = render_segmentation(t, mesh, cam)
    iou = [flow_iou(s, seg_render, compute_flow(s, seg_render))
           for s in (_small(old, cam)[1], _small(new, cam)[1])]
    return {"flow_iou_old": round(iou[0], 4), "flow_iou_new": round(iou[1], 4),
            "kept": bool(iou[1] >= iou[0])}


def prepare_view(t, mesh: Mesh, photo: _Photo, cam_full: Camera, cfg: RefineConfig,
                 prev_texture: np.ndarray) -> dict:
    """§4.2 for one view of v^k at ``cfg.size``: Seg(I^{S,k}), f^k, I^W, surrogate texture T^k.

    Returns {"camera": full-size Camera, "texture": (T, T, 3) float32, "flow": (h, w, 2) float32
    px or None, "seg_render": (h, w) uint8, "info": dict of timings and flow size}.
    """
    from mitsuface.project_photons import class_iou, project_photons, render_segmentation
    from mitsuface.warp_flow import compute_flow, warp_image
    cam = scale_camera(cam_full, cfg.size)
    img, seg_photo = _small(photo, cam)
    info = {}
    t0 = time.perf_counter()
    seg_render = render_segmentation(t, mesh, cam)
    f = None
    if cfg.warp or cfg.sem:
        f = compute_flow(seg_photo, seg_render)
        info["max_flow_px"] = round(float(np.linalg.norm(f, axis=2).max()), 3)
        info["mean_iou_before"] = round(float(np.mean(list(class_iou(seg_photo, seg_render).values()) or [0])), 4)
        info["mean_iou_after"] = round(flow_iou(seg_photo, seg_render, f), 4)
    info["flow_s"] = round(time.perf_counter() - t0, 2)
    t0 = time.perf_counter()
    tex, cov = project_photons(warp_image(img, f) if cfg.warp else img, mesh, cam,
                               cfg.texture_size, prev_texture)
    info["projection_s"] = round(time.perf_counter() - t0, 2)
    info["covered_texels"] = int((cov > 0.5).sum())
    return {"camera": cam_full, "texture": tex, "flow": f if cfg.sem else None,
            "seg_render": seg_render, "info": info}


#: :func:`xview_pnp`: RANSAC reprojection threshold (px at 512 px), the least inlier fraction and
#: the largest rotation change (degrees) for the new camera to be taken.
XVIEW_PNP_PX, XVIEW_PNP_MIN_INLIERS, XVIEW_PNP_MAX_DEG = 2.0, 0.4, 5.0


def xview_pnp(mesh: Mesh, front: str, small: dict, texture_size: int) -> tuple:
    """Camera of every view d ≠ ``front`` re-placed from the front photo's texture: the L_xview
    correspondences front → d (:func:`mitsuface.cross_view.pair_terms`: surface points of v^k
    where photo front's texture lands, and the pixels of photo d the flow matches them to) give
    2-D/3-D pairs; OpenCV PnP (RANSAC, started from the current camera) solves camera d. Taken
    when at least :data:`XVIEW_PNP_MIN_INLIERS` of the pairs are inliers and the rotation moves
    by at most :data:`XVIEW_PNP_MAX_DEG`. small: {view: (photo, camera, face mask)} at the
    refinement size. Returns ``(small with the new cameras, info per view)``.

    Measured (development seeds 21–25, ``scenes/refine_xview.toml``,
    benchmarks/results/refine_stereo_dev_xview_pnp.json): worse than the aligned cameras on 3 of
    5 subjects with L_xview alone (median change −15.6 % vs −18.4 %), 4 of 5 with the full
    preset: the 2-D/3-D pairs sit on the start mesh, whose error they carry; hence off."""
    import cv2
    from mitsuface.cross_view import pair_terms
    from mitsuface.project_photons import _interp
    out, info = dict(small), {}
    if front not in small:
        return out, info
    img_f, cam_f, _ = small[front]
    for d, (img_d, cam_d, face_d) in small.items():
        if d == front:
            continue
        pr = pair_terms(mesh, img_f, cam_f, img_d, cam_d, face_d, texture_size)
        sm = pr.samples
        if len(sm.face) < 50:
            info[d] = {"taken": False, "reason": f"{len(sm.face)} pairs"}
            continue
        X = _interp(mesh.vertices.astype(np.float64), mesh, sm.face, sm.bary)
        r0, _ = cv2.Rodrigues(cam_d.R)
        ok, rvec, tvec, inl = cv2.solvePnPRansac(
            X, pr.target_k.astype(np.float64), cam_d.K, None, r0.copy(),
            cam_d.t.reshape(3, 1).copy(), useExtrinsicGuess=True, iterationsCount=200,
            reprojectionError=XVIEW_PNP_PX * cam_d.width / 512.0)
        frac = 0.0 if inl is None else len(inl) / len(X)
        R = cv2.Rodrigues(rvec)[0] if ok else cam_d.R
        dr = float(np.degrees(np.arccos(np.clip((np.trace(R @ cam_d.R.T) - 1) / 2, -1, 1))))
        taken = bool(ok and frac >= XVIEW_PNP_MIN_INLIERS and dr <= XVIEW_PNP_MAX_DEG)
        info[d] = {"taken": taken, "pairs": int(len(X)), "inliers": round(frac, 3),
                   "rotation_change_deg": round(dr, 3),
                   "translation_change_mm": round(float(1e3 * np.linalg.norm(tvec.ravel() - cam_d.t)), 2)}
        if taken:
            out[d] = (img_d, Camera(cam_d.K, cam_d.width, cam_d.height, R, tvec.ravel()), face_d)
    return out, info


def view_lighting(align_dir: Path, cams: dict) -> dict | None:
    """{view: (9, 3) head-frame SH} from ``align_dir/lighting.json`` (world SH, each view's head
    yaw from its camera, :func:`mitsuface.estimate_lighting.head_rotation`), None without it."""
    from mitsuface.align_rigid import head_yaw_from_camera
    from mitsuface.estimate_lighting import head_rotation
    f = Path(align_dir) / "lighting.json"
    if not f.is_file():
        return None
    world = np.asarray(json.loads(f.read_text())["sh_world"], np.float64)
    return {v: head_rotation(head_yaw_from_camera(c)) @ world for v, c in cams.items()}


def _xview_pairs(mesh: Mesh, used, small, cfg, progress: bool, k: int, light=None,
                 stride: int = 2) -> tuple:
    """The L_xview pairs (:mod:`mitsuface.cross_view`): for every pair (j → d) of
    ``cfg.xview_pairs`` (empty: each used view j and its used neighbours d of
    :data:`~mitsuface.cross_view.PAIRS`) photo j projected onto ``mesh`` and seen from camera d.
    small: {view: (photo, camera, face mask)}; stride: every stride-th pixel row and column of
    view d is a sample. Returns ``([XViewPair], info)`` (info per pair: samples, parallax,
    seconds)."""
    from tqdm import tqdm
    from mitsuface.cross_view import PAIRS, pair_terms
    from mitsuface.project_photons import project_photons
    info, out = {}, []
    pairs = ([tuple(x.split("->")) for x in cfg.xview_pairs] if cfg.xview_pairs else
             [(j, d) for j in used for d in PAIRS.get(j, ())])
    pairs = [(j, d) for j, d in pairs if j in used and d in used]
    tex = {}
    for j, d in tqdm(pairs, desc=f"outer {k}: cross-view flow", unit="pair", leave=False,
                     disable=not progress):
        t0 = time.perf_counter()
        img_j, cam_j, _ = small[j]
        img_d, cam_d, face_d = small[d]
        if j not in tex:
            tex[j] = project_photons(img_j, mesh, cam_j, cfg.texture_size)[0]
        pr = pair_terms(mesh, img_j, cam_j, img_d, cam_d, face_d, cfg.texture_size,
                        stride=stride, texture_j=tex[j], src=j, dst=d,
                        relight=None if light is None else (light[j], light[d]),
                        flow=cfg.xview_flow, contrast_mask=cfg.xview_mask)
        out.append(pr)
        info[f"{j}->{d}"] = {**pr.info, "seconds": round(time.perf_counter() - t0, 2)}
    return out, info


def rescale_pairs(prs, scale: float) -> list:
    """:class:`~mitsuface.cross_view.XViewPair` s computed at one image size expressed at another
    (``scale`` = new px per old px, the :func:`scale_camera` convention): pixel positions
    p → (p + ½)·scale − ½, px_per_m × scale; surface samples (face, barycentrics), X* and the
    normals are size-free and kept."""
    from mitsuface.cross_view import XViewPair
    from mitsuface.refine_geometry import SemSamples
    px = lambda a: (np.asarray(a, np.float64) + 0.5) * scale - 0.5  # noqa: E731
    return [XViewPair(p.src, p.dst, SemSamples(p.samples.face, p.samples.bary, px(p.samples.pixel)),
                      px(p.target_k), px(p.target_j), p.points, p.normals, p.px_per_m * scale,
                      p.info) for p in prs]


def _with_xview(mesh: Mesh, used, rviews, small, cfg, progress: bool, k: int, light=None,
                drop_faces=None, scale: float = 1.0, stride: int = 2):
    """The views of refine_k with their L_xview terms (:func:`_xview_pairs`; each pair's term goes
    to its destination view d). drop_faces: None or (F,) bool, faces whose samples are dropped
    (``[run] xview_exclude``; the count per pair goes to info as ``samples_excluded``); scale:
    the refinement's px per px of ``small`` (``[run] xview_size``: pixel positions
    p → (p + ½)·scale − ½, px_per_m × scale); stride: :func:`_xview_pairs`'s. Returns
    ``(views, info)``."""
    prs, info = _xview_pairs(mesh, used, small, cfg, progress, k, light, stride)
    if scale != 1.0:
        prs = rescale_pairs(prs, scale)
        for key in info:
            info[key]["flow_size_px"] = max(small[used[0]][1].width, small[used[0]][1].height)
    if drop_faces is not None:
        from mitsuface.cross_view import subset_pair
        kept = []
        for pr in prs:
            keep = ~drop_faces[pr.samples.face]
            info[f"{pr.src}->{pr.dst}"]["samples_excluded"] = int((~keep).sum())
            kept.append(subset_pair(pr, keep))
        prs = kept
    terms = {v: [pr.term() for pr in prs if pr.dst == v and len(pr.samples.face)] for v in used}
    return [replace(rv, xview=tuple(terms[v])) for v, rv in zip(used, rviews)], info


def _flow_views(views, cams: dict, photos: dict, cfg, size: int) -> tuple:
    """The photos of ``views`` for a cross-view flow at long side ``size`` (0: ``cfg.size``; at
    most the photos' own size): ``({view: (photo, camera, face mask)}, cfg)``, the config with
    that size and the texture size scaled by it (``cfg`` itself at the refinement size)."""
    size = min(size, *(max(cams[v].width, cams[v].height) for v in views)) if size else cfg.size
    fcfg = cfg if size == cfg.size else replace(
        cfg, size=size, texture_size=max(16, round(cfg.texture_size * size / cfg.size)))
    small = {}
    for v in views:
        cam = scale_camera(cams[v], size)
        img, seg = _small(photos[v], cam)
        small[v] = (img, cam, seg > 0)
    return small, fcfg


def stiff_weight(template, cfg) -> np.ndarray | None:
    """(V,) float32 per-vertex L_laplace weights ω: ``cfg.stiff_factor`` on every vertex of a face
    of the ``cfg.stiff_regions`` template regions, 1 elsewhere; None without stiff regions."""
    if not cfg.stiff_regions:
        return None
    ids = [template.region_id(n) for n in cfg.stiff_regions]
    w = np.ones(template.mesh.n_vertices, np.float32)
    w[np.unique(template.mesh.faces[np.isin(template.region, ids)])] = cfg.stiff_factor
    return w


def rebundle_cameras(mesh: Mesh, views, cams: dict, photos: dict, cfg, progress: bool, k: int,
                     ref: dict | None = None):
    """The cameras of ``views`` re-solved by bundle adjustment on ``mesh``'s L_xview
    correspondences at ``cfg.xview_bundle_size`` (0: ``cfg.size``; the texture T'_j at
    ``texture_size`` × that / ``size``, the reprojection σ :data:`~mitsuface.xview_bundle.SIGMA_PX`
    × that / ``size``: the same weights in the refinement's px; :func:`_xview_pairs`,
    :func:`mitsuface.xview_bundle.bundle_cameras`), returned at full size with the input
    intrinsics: ``({view: Camera}, info)``. ref: full-size cameras to re-gauge onto (default
    ``cams``; :func:`mitsuface.xview_bundle.bundle_cameras`)."""
    from mitsuface.xview_bundle import SIGMA_PX, bundle_cameras
    small, bcfg = _flow_views(views, cams, photos, cfg, cfg.xview_bundle_size)
    size = bcfg.size
    prs, pinfo = _xview_pairs(mesh, views, small, bcfg, progress, k)
    new, info = bundle_cameras(mesh, {v: c for v, (_, c, _) in small.items()}, prs,
                               regauge_mode=cfg.xview_regauge,
                               sigma_px=SIGMA_PX * size / cfg.size,
                               ref=None if ref is None else {v: scale_camera(ref[v], size) for v in views})
    info["size"] = size
    info["pair_samples"] = {key: int(p.get("samples", 0)) for key, p in pinfo.items()}
    dropped = (info.get("regauge") or {}).get("robust_dropped")
    if dropped:
        shift = info["regauge"]["robust_shift_deg"][dropped]
        print(f"mitsuface: refine: bundle {k}: the camera of {dropped} disagrees with the other views "
              f"(alone it turns the re-gauge by {shift:.1f}°); left out of the re-gauge",
              file=sys.stderr)
    return {v: Camera(cams[v].K, cams[v].width, cams[v].height, new[v].R, new[v].t)
            for v in views}, info


def aligned_bundle(align_dir: Path, views, cfg) -> dict | None:
    """``align_dir/bundle.json`` (:func:`mitsuface.pipeline.bundle_aligned`) when ``mitsuface
    align`` bundled ``views`` with the settings this config's start bundle would use (then its
    poses are that bundle's result and the refine run reuses them), else None. Profiles that
    joined through the alignment's profile gate and were re-gauged onto the first bundle
    (``"profile_gate"`` ``"regauge"``) do not count: the other views' cameras are that first
    bundle's; without the re-gauge every camera is the bundle over all of them."""
    f = Path(align_dir) / "bundle.json"
    if not f.is_file():
        return None
    info = json.loads(f.read_text())
    gate = info.get("profile_gate") or {}
    solved = [v for v in info.get("bundled_views", ())
              if "regauge" not in gate or v not in gate.get("joined", ())]
    base = RefineConfig()
    same = (solved == list(views)
            and all(getattr(cfg, k) == v for k, v in info.get("settings", {}).items())
            and cfg.xview_pairs == base.xview_pairs and cfg.xview_flow == base.xview_flow
            and cfg.xview_mask == base.xview_mask)
    return info if same else None


#: Rounds of :func:`settle_cameras` stop early once no camera turns by more than this (deg)
#: from one round to the next.
BUNDLE_SETTLE_DEG = 0.05


def settle_cameras(mesh: Mesh, views, cams: dict, photos: dict, cfg, progress: bool, k: int,
                   min_samples: bool = False):
    """:func:`rebundle_cameras` repeated ``cfg.xview_bundle_rounds`` times, each round's
    cross-view flow and texture projections made with the previous round's cameras (the flow of
    badly aligned cameras is itself biased towards them, so one bundle corrects a bad start only
    part of the way); stops early when no camera turns by more than :data:`BUNDLE_SETTLE_DEG`.
    Returns ``({view: Camera}, info)``: the last round's info plus ``"rounds"``, per round the
    largest rotation (deg) and camera-centre move (mm) against the round's input cameras.
    With ``"icp_average"`` (a fraction of the ICP map) every round re-gauges onto the first
    round's input cameras (the fractions would otherwise compound over the rounds towards the
    full ICP fit).
    With ``cfg.xview_min_samples`` and ``min_samples=True`` the views of :func:`unsupported_views`
    after the first round are left out and the bundle starts again without them; ``info["left_out"]``
    is {view: its samples}, and the returned cameras are those of the other views."""
    from mitsuface.align_rigid import pose_change
    from mitsuface.xview_bundle import ICP_FRACTION
    rounds, info, left_out = [], {}, {}
    ref = dict(cams) if ICP_FRACTION.get(cfg.xview_regauge, 1.0) < 1.0 else None
    views, r = list(views), 0
    while r < max(1, cfg.xview_bundle_rounds):
        new, info = rebundle_cameras(mesh, views, cams, photos, cfg, progress, k, ref=ref)
        if r == 0 and min_samples and cfg.xview_min_samples and not left_out:
            bad = unsupported_views(info["pair_samples"], views, cfg.xview_min_samples, cfg.front)
            if bad:   # [run] xview_min_samples: no other view confirms these cameras
                left_out = bad
                views = [v for v in views if v not in bad]
                print(f"mitsuface: refine: bundle {k}: too few cross-view samples for "
                      f"{', '.join(f'{v} ({n})' for v, n in bad.items())} (< {cfg.xview_min_samples}); "
                      f"left out of the refinement", file=sys.stderr)
                continue
        moves = [pose_change(new[v], cams[v]) for v in views]
        rounds.append({"max_rotation_deg": round(max(m[0] for m in moves), 4),
                       "max_centre_mm": round(max(m[1] for m in moves), 3)})
        cams = {**cams, **new}
        if r > 0 and rounds[-1]["max_rotation_deg"] < BUNDLE_SETTLE_DEG:
            break
        r += 1
    return {v: cams[v] for v in views}, {**info, "rounds": rounds,
                                         **({"left_out": left_out} if left_out else {})}


def unsupported_views(pair_samples: dict, views, min_samples: int, front: str) -> dict:
    """{view: samples} of the ``views`` other than ``front`` whose L_xview pairs have fewer than
    ``min_samples`` samples in all. pair_samples: {"j->d": samples} (:func:`_xview_pairs`'s
    info); a view counts the pairs it is the source or the destination of."""
    tot = {v: 0 for v in views}
    for key, n in pair_samples.items():
        for v in key.split("->"):
            if v in tot:
                tot[v] += int(n)
    return {v: n for v, n in tot.items() if v != front and n < min_samples}


def realign_view(mesh: Mesh, photo: _Photo, cam: Camera, texture: np.ndarray, iters: int):
    """§4.4 re-alignment of one view on the current geometry with a texture of the previous
    iteration (:func:`~mitsuface.align_rigid.refine_pose_sliding`, full-size photo). Views
    without photo landmarks keep ``cam``. Returns ``(camera, diagnostics)``."""
    from mitsuface.align_rigid import refine_pose_sliding
    if iters == 0 or photo.landmarks is None:
        return cam, [{"status": "kept" if iters == 0 else "no_photo_landmarks"}]
    try:
        return refine_pose_sliding(photo.rgb8, mesh, texture, cam, iters=iters,
                                   photo_landmarks=photo.landmarks)
    except ValueError as exc:
        return cam, [{"status": f"kept ({exc})"}]


def render_view(mesh: Mesh, texture: np.ndarray, cam: Camera, spp: int, seed: int = 0) -> np.ndarray:
    """Ψ(v, T, L^a, T_cam): (h, w, 3) float32 linear render of the refine scene (no gradients)."""
    from mitsuface.scene import render_refine
    return render_refine(mesh, texture, cam, spp, seed)


def side_by_side(photo: np.ndarray, before: np.ndarray, after: np.ndarray, out: Path,
                 mask: np.ndarray | None = None) -> None:
    """PNG (sRGB) of photo | render of v^k | render of v^{k+1} | |after − photo| ×4 (inside
    ``mask`` (h, w) bool, the pixels L_photo compares; black outside), labelled."""
    from mitsuface.pipeline import contact_sheet
    diff = np.clip(4 * np.abs(after - photo), 0, 1).astype(np.float32)
    if mask is not None:
        diff = diff * np.asarray(mask, np.float32)[..., None]
    contact_sheet([photo, before, after, diff], ["photo", "before", "after", "|diff| x4"], out)


# ------------------------------------------------------------------------------ the job
def refine_capture(capture, out, config=None, resume: bool = False, progress: bool = True,
                   align_run=None, stop_after: str | None = None) -> dict:
    """Run alignment → surrogate textures → refinement for ``config.outer`` outer iterations.

    capture: synthetic subject folder, its ``capture/``, or a folder of photos + cameras.json.
    out: the run folder (new or empty; with ``resume=True`` an unfinished run of the same config).
    config: a :class:`RefineConfig`, a TOML path, or None (``scenes/refine.toml``).
    align_run: optional finished ``mitsuface align`` run folder of this capture to copy instead
    of aligning again (e.g. several configs on one capture). stop_after: stop once this stage is
    finished (staged runs, tests). Returns the summary dict (``RUN/summary.json``).
    Module docstring: the stages and the files.
    """
    from tqdm import tqdm
    from mitsuface.mesh_validity import self_intersecting_pairs, validity_report
    from mitsuface.pipeline import align_capture
    from mitsuface.refine_geometry import (RefineView, contour_distance_flow, contour_flow_gate,
                                           contour_normal_flow, refine_views, sem_mask)
    from mitsuface.template import load_template
    from mitsuface.imageio import load_image, save_exr
    cfg = config if isinstance(config, RefineConfig) else load_config(config)
    capture, out = Path(capture), Path(out)
    if not capture.exists():
        raise InputError(f"'{capture}': capture folder not found")
    t = load_template(cfg.template)
    for name in ("sem_exclude", "xview_exclude", "stiff_regions"):
        bad = [n for n in getattr(cfg, name) if n not in t.region_names]
        if bad:
            raise InputError(f"{name}: unknown template region(s) {', '.join(bad)} (known: "
                             f"{', '.join(t.region_names)})")
    xview_drop = (np.isin(t.region, [t.region_id(n) for n in cfg.xview_exclude])
                  if cfg.xview_exclude else None)
    run = _Run(out, capture, cfg, resume)
    stages = ["align", "start"] + (["bundle"] if cfg.xview_bundle else []) + [s for k in range(cfg.outer) for s in (f"prepare_{k}", f"refine_{k}")] + ["report"]
    if stop_after is not None and stop_after not in stages:
        raise ValueError(f"refine_capture(): stop_after {stop_after!r} is not a stage ({', '.join(stages)})")
    bar = tqdm(stages, desc="refine stages", unit="stage", disable=not progress)
    photos = None

    def stopped(stage):
        return stop_after is not None and stage == stop_after

    # ---- align (§4.1)
    if not run.done("align"):
        t0 = time.perf_counter()
        part = run.partial("align")
        if align_run is not None:
            src = Path(align_run)
            if not (src / "summary.json").is_file():
                raise InputError(f"--align-run '{src}': not a finished alignment run")
            shutil.rmtree(part)
            shutil.copytree(src, part)
        else:
            align_capture(capture, part, template=cfg.template, progress=progress,
                          dense=cfg.dense_align, head_fit=cfg.start == "structure")
        run.finish("align", time.perf_counter() - t0)
    bar.update()
    if stopped("align"):
        return {"stopped_after": "align"}
    align_dir = out / "align"
    photos = _load_photos(align_dir, capture, cfg.views)
    if cfg.front not in photos:
        raise InputError(f"'{capture}': the front view '{cfg.front}' could not be aligned")
    missing = [v for v in cfg.views if v not in photos]
    if missing:
        print(f"mitsuface: refine: view(s) {', '.join(missing)} not aligned; left out", file=sys.stderr)
    views_all = [v for v in cfg.views if v in photos]

    # ---- start geometry v⁰ (template fitted to the landmarks by its identity basis)
    if not run.done("start"):
        t0 = time.perf_counter()
        part = run.partial("start")
        from mitsuface.project_photons import fitted_head
        mesh0 = fitted_head(align_dir, t)
        if cfg.start == "structure":  # [run] start: the alignment's head.ply (structure_fit)
            from mitsuface.evaluate import load_mesh_file
            hp = align_dir / "head.ply"
            if not hp.is_file():
                raise InputError(f"'{hp}': [run] start = \"structure\" needs the head.ply that "
                                 f"mitsuface align writes after its bundle (photos of >= 1024 px)")
            hv = load_mesh_file(hp).vertices
            if hv.shape != mesh0.vertices.shape:
                raise InputError(f"'{hp}': {hv.shape[0]} vertices, the template has {mesh0.vertices.shape[0]}")
            from mitsuface.synth import write_mesh_files
            write_mesh_files(mesh0, part, "landmark_fitted")
            mesh0 = mesh0.with_vertices(np.asarray(hv, np.float32))
        _mesh_files(mesh0, part)
        np.save(part / "self_intersecting_pairs.npy", self_intersecting_pairs(mesh0))
        run.finish("start", time.perf_counter() - t0)
    bar.update()
    if stopped("start"):
        return {"stopped_after": "start"}
    mesh0 = t.mesh.with_vertices(np.load(out / "start" / "vertices.npy"))
    pairs0 = np.load(out / "start" / "self_intersecting_pairs.npy")
    albedo_T = None
    mesh, cams, textures = mesh0, {}, {}
    for v in views_all:
        cams[v] = Camera.from_json((align_dir / "poses" / f"{v}.json").read_text())

    # ---- bundle ([run] xview_bundle): every camera re-solved on the L_xview correspondences
    if cfg.xview_bundle:
        if not run.done("bundle"):
            t0 = time.perf_counter()
            part = run.partial("bundle")
            done = aligned_bundle(align_dir, views_all, cfg)
            if done is not None:      # mitsuface align already bundled these views so
                new, info = dict(cams), {**done, "reused": "align/bundle.json"}
            else:
                new, info = settle_cameras(mesh0, views_all, cams, photos, cfg, progress, 0,
                                           min_samples=True)
            (part / "poses").mkdir()
            for v in views_all:     # a view left out keeps its aligned camera
                _json_atomic(part / "poses" / f"{v}.json", json.loads(new.get(v, cams[v]).to_json()))
            _json_atomic(part / "bundle.json", info)
            run.finish("bundle", time.perf_counter() - t0)
        bar.update()
        for v in views_all:
            cams[v] = Camera.from_json((out / "bundle" / "poses" / f"{v}.json").read_text())
        left_out = json.loads((out / "bundle" / "bundle.json").read_text()).get("left_out", {})
        views_all = [v for v in views_all if v not in left_out]  # [run] xview_min_samples
        if stopped("bundle"):
            return {"stopped_after": "bundle"}

    lap_w = stiff_weight(t, cfg)
    for k in range(cfg.outer):
        used = [cfg.front] if ((k == 0 and cfg.front_first) or cfg.front_only) else views_all
        # ---- prepare_k: cameras, flows, surrogate textures on v^k
        stage = f"prepare_{k}"
        if not run.done(stage):
            t0 = time.perf_counter()
            part = run.partial(stage)
            meta = {"views": used, "outer": k, "info": {}, "realign": {}}
            rebundle = k > 0 and cfg.xview_bundle and cfg.xview_rebundle and len(used) > 1
            if rebundle:  # the cameras re-solved on v^k's L_xview correspondences
                rcfg = (replace(cfg, xview_bundle_rounds=cfg.xview_rebundle_rounds)
                        if cfg.xview_rebundle_rounds else cfg)
                new, meta["bundle"] = settle_cameras(mesh, used, cams, photos, rcfg, progress, k)
                cams.update(new)
            front_cam = cams[cfg.front]
            for v in tqdm(used, desc=f"outer {k}: flow + texture", unit="view", leave=False,
                          disable=not progress):
                cam = cams[v]
                if k > 0 and not rebundle:
                    ref_tex = textures.get(v, textures.get(cfg.front))
                    cam, diag = realign_view(mesh, photos[v], cam, ref_tex, cfg.realign_iters)
                    meta["realign"][v] = diag
                turn = resegment_turn(photos[v], cam, front_cam) if v != cfg.front else None
                if (cfg.resegment_deg > 0 and photos[v].landmarks is None and turn is not None
                        and turn > cfg.resegment_deg):  # [run] resegment_deg: Seg(I^R) again
                    t1 = time.perf_counter()
                    new = resegment_photo(t, mesh, photos[v], cam, front_cam)
                    rec = {"turned_deg": round(turn, 3), "front_camera": json.loads(front_cam.to_json())}
                    if cfg.resegment_guard:  # kept only when the flow explains it as well
                        rec.update(resegment_check(t, mesh, photos[v], new, cam, cfg))
                    rec["seconds"] = round(time.perf_counter() - t1, 2)
                    if rec.get("kept", True):
                        photos[v] = new
                        _labels_png(part / f"{v}_seg_photo.png", new.seg)
                        meta.setdefault("resegmented", {})[v] = round(turn, 3)
                    else:      # written for a look, not used
                        _labels_png(part / f"{v}_seg_photo_rejected.png", new.seg)
                        meta.setdefault("resegment_rejected", {})[v] = {
                            k: rec[k] for k in ("turned_deg", "flow_iou_old", "flow_iou_new")}
                    _json_atomic(part / f"{v}_seg_photo.json", rec)
                if v in textures:
                    prev = textures[v]
                else:
                    import cv2
                    if albedo_T is None:
                        albedo_T = cv2.resize(t.albedo.astype(np.float32),
                                              (cfg.texture_size, cfg.texture_size),
                                              interpolation=cv2.INTER_AREA)
                    prev = albedo_T
                r = prepare_view(t, mesh, photos[v], cam, cfg, prev)
                _json_atomic(part / f"{v}_camera.json", json.loads(cam.to_json()))
                save_exr(part / f"{v}_texture.exr", r["texture"])
                if r["flow"] is not None:
                    np.save(part / f"{v}_flow.npy", r["flow"])
                _labels_png(part / f"{v}_seg_render.png", r["seg_render"])
                meta["info"][v] = r["info"]
            _json_atomic(part / "prepare.json", meta)
            run.finish(stage, time.perf_counter() - t0)
        bar.update()
        prep = out / stage
        for v in used:
            cams[v] = Camera.from_json((prep / f"{v}_camera.json").read_text())
            textures[v] = load_image(prep / f"{v}_texture.exr")
            if (prep / f"{v}_seg_photo.png").is_file():  # re-segmented in this stage (resume)
                import cv2
                fc = Camera.from_json(json.dumps(json.loads((prep / f"{v}_seg_photo.json")
                                                            .read_text())["front_camera"]))
                photos[v] = replace(photos[v], seg=cv2.imread(str(prep / f"{v}_seg_photo.png"),
                                                              cv2.IMREAD_UNCHANGED),
                                    seg_turn=_turn(cams[v], fc))
        if stopped(stage):
            return {"stopped_after": stage}

        # ---- refine_k: v^{k+1}
        stage = f"refine_{k}"
        if not run.done(stage):
            t0 = time.perf_counter()
            part = run.partial(stage)
            rviews, small = [], {}
            for v in used:
                cam = scale_camera(cams[v], cfg.size)
                img, seg = _small(photos[v], cam)
                flow = np.load(prep / f"{v}_flow.npy") if (prep / f"{v}_flow.npy").is_file() else None
                seg_r = None
                if cfg.sem_outer and k not in cfg.sem_outer:  # [run] sem_outer: no L_sem^k here
                    flow = None
                if flow is not None:
                    import cv2
                    seg_k = cv2.imread(str(prep / f"{v}_seg_render.png"), cv2.IMREAD_UNCHANGED)
                    seg_r = sem_mask(t, mesh, cam, seg_k, cfg.sem_band_px, cfg.sem_exclude,
                                     cfg.sem_edges)
                    if cfg.sem_flow == "normal":  # [run] sem_flow
                        flow = contour_normal_flow(flow, seg_k)
                    elif cfg.sem_flow == "distance":
                        flow = contour_distance_flow(seg, seg_k)
                    elif cfg.sem_flow == "gated":
                        seg_r &= contour_flow_gate(flow, seg)
                rviews.append(RefineView(textures[v], cam, img, seg > 0, flow=flow, sem_mask=seg_r))
                small[v] = (img, cam, seg > 0)
            xview_info = None
            if weights_of(cfg).xview > 0 and len(used) > 1:
                xsmall, pnp_info = (xview_pnp(mesh, cfg.front, small, cfg.texture_size)
                                    if cfg.xview_pnp else (small, None))
                xcfg, xscale, xstride = cfg, 1.0, 2
                if cfg.xview_size and not cfg.xview_pnp:  # [run] xview_size
                    xsmall, xcfg = _flow_views(used, cams, photos, cfg, cfg.xview_size)
                    xscale = small[used[0]][1].width / xsmall[used[0]][1].width
                    xstride = max(1, round(2 / xscale))
                light = (view_lighting(align_dir, {v: xsmall[v][1] for v in used})
                         if cfg.xview_relight else None)
                rviews, xview_info = _with_xview(mesh, used, rviews, xsmall, xcfg, progress, k,
                                                 light, xview_drop, xscale, xstride)
                if pnp_info is not None:
                    xview_info = {**xview_info, "pnp": pnp_info}
            t1 = time.perf_counter()
            res = refine_views(mesh, rviews, cfg.iters, weights_of(cfg), spp=cfg.spp,
                               seed=cfg.seed + 100000 * k, camera_fixed=used.index(cfg.front)
                               if cfg.front in used else 0,
                               rest=mesh0 if cfg.regularize_to == "start" else None,
                               laplace_weight=lap_w)
            refine_s = time.perf_counter() - t1
            repair = None
            if cfg.resolve_intersections:
                from mitsuface.resolve_intersections import resolve_intersections
                fixed, repair = resolve_intersections(res.mesh, mesh0, t, pairs0)
                res = replace(res, mesh=fixed)
            _mesh_files(res.mesh, part)
            # the jointly refined extrinsics (= the prepared cameras when camera_lr = 0), full size
            (part / "cameras").mkdir()
            cam_info = {}
            for j, v in enumerate(used):
                rc = res.cameras[j]
                full = Camera(cams[v].K, cams[v].width, cams[v].height, rc.R, rc.t)
                _json_atomic(part / "cameras" / f"{v}.json", json.loads(full.to_json()))
                if res.camera_q is not None and res.camera_q[j].any():
                    from mitsuface.refine_geometry import camera_scales
                    s_w, s_t = camera_scales(rc)
                    q = res.camera_q[j]
                    cam_info[v] = {"q_px": [round(float(x), 4) for x in q],
                                   "rotation_deg": round(float(np.degrees(np.linalg.norm(q[:3]) * s_w)), 4),
                                   "translation_mm": round(float(1e3 * np.linalg.norm(q[3:]) * s_t), 3)}
            (part / "renders").mkdir()
            for v in tqdm(used, desc=f"outer {k}: renders", unit="view", leave=False,
                          disable=not progress):
                img, cam, face = small[v]
                side_by_side(img, render_view(mesh, textures[v], cam, cfg.render_spp),
                             render_view(res.mesh, textures[v], res.cameras[used.index(v)],
                                         cfg.render_spp),
                             part / "renders" / f"{v}.png", face)
            validity = validity_report(res.mesh, mesh0, pairs0)
            sec = res.history.get("seconds", [])
            _json_atomic(part / "history.json", {
                "outer": k, "views": used, "iters": cfg.iters, "history": res.history,
                "refine_s": round(refine_s, 2),
                "s_per_iter_median": round(float(np.median(sec[1:] or sec)), 4) if sec else None,
                "max_vertex_move_mm": round(float(1e3 * np.linalg.norm(
                    res.mesh.vertices - mesh.vertices, axis=1).max()), 4),
                "validity": validity, "repair": repair, "peak_rss_mib": peak_rss_mib(),
                "camera_correction": cam_info, "xview": xview_info})
            run.finish(stage, time.perf_counter() - t0)
        bar.update()
        mesh = t.mesh.with_vertices(np.load(out / stage / "vertices.npy"))
        for v in used:  # the next outer iteration starts from the refined cameras
            f = out / stage / "cameras" / f"{v}.json"
            if f.is_file():
                cams[v] = Camera.from_json(f.read_text())
        if stopped(stage):
            return {"stopped_after": stage}

    # ---- report
    if not run.done("report"):
        t0 = time.perf_counter()
        log = _log(out, cfg, run.state)
        _json_atomic(out / "log.json", log)
        summary = {k: log[k] for k in ("capture", "views", "final_mesh", "validity",
                                       "seconds_total", "s_per_iter_median", "peak_rss_mib")}
        summary["outer"] = cfg.outer
        summary["L_photo_first_last"] = [[o["losses"]["L_photo"][0], o["losses"]["L_photo"][-1]]
                                         if o["losses"].get("L_photo") else None for o in log["outer"]]
        _json_atomic(out / "summary.json", summary)
        run.finish("report", time.perf_counter() - t0, folder=False)
    bar.update()
    bar.close()
    return json.loads((out / "summary.json").read_text())


def _log(out: Path, cfg: RefineConfig, state: dict) -> dict:
    """log.json: per outer iteration the views, losses and seconds per iteration, validity."""
    outer, secs, first = [], [], []
    for k in range(cfg.outer):
        h = json.loads((out / f"refine_{k}" / "history.json").read_text())
        p = json.loads((out / f"prepare_{k}" / "prepare.json").read_text())
        secs += h["history"].get("seconds", [])[1:]   # the first iteration includes the JIT
        first += h["history"].get("seconds", [])[:1]
        outer.append({"outer": k, "views": h["views"], "iters": h["iters"],
                      "losses": {n: h["history"][n] for n in h["history"]
                                 if n not in ("seconds", "head_motion")},
                      "head_motion": h["history"].get("head_motion"),
                      "seconds_per_iter": h["history"].get("seconds", []),
                      "s_per_iter_median": h["s_per_iter_median"], "refine_s": h["refine_s"],
                      "prepare": p["info"], "realign": p["realign"],
                      "camera_correction": h.get("camera_correction", {}),
                      "mesh": f"refine_{k}/mesh.ply", "mesh_obj": f"refine_{k}/mesh.obj",
                      "renders": sorted(f"refine_{k}/renders/{q.name}"
                                        for q in (out / f"refine_{k}" / "renders").glob("*.png")),
                      "max_vertex_move_mm": h["max_vertex_move_mm"], "validity": h["validity"],
                      "peak_rss_mib": h["peak_rss_mib"]})
    last = outer[-1]
    return {"capture": state["capture"], "config": cfg.to_json(), "outer": outer,
            "views": sorted({v for o in outer for v in o["views"]}),
            "start_mesh": "start/mesh.ply", "final_mesh": last["mesh"],
            "validity": last["validity"],
            "stage_seconds": state["seconds"], "seconds_total": round(sum(state["seconds"].values()), 2),
            "s_per_iter_median": round(float(np.median(secs or first)), 4) if (secs or first) else None,
            "peak_rss_mib": max(list(state["peak_rss_mib"].values()) + [peak_rss_mib()]),
            "note": "seconds_total sums the stages' wall time (over resumed sessions); peak_rss_mib "
                    "is the largest ru_maxrss of the processes that ran the stages"}


# ------------------------------------------------------------------------------ report (synthetic)
def _report_cameras(run: Path, truth: Path) -> list:
    """Rows {"view", "cameras", "rotation_deg", "centre_mm", "rotation_deg_head", "centre_mm_head"}
    of the aligned and the final cameras against the truth (``evaluate_run`` of the refine run;
    ``_head``: relative to the fitted / refined head, None without a same-topology truth); [] when
    the truth has no cameras."""
    from mitsuface.evaluate import evaluate_run
    if not (truth / "views.json").is_file():
        return []
    ev = evaluate_run(run, truth)
    rows = []
    for name, views in (("aligned", ev["views"]), ("final", ev["refined"]["views"])):
        for v, r in views.items():
            rows.append({"view": v, "cameras": name, "rotation_deg": round(r["rotation_error_deg"], 3),
                         "centre_mm": round(r["position_error_mm"], 2),
                         "rotation_deg_head": r.get("rotation_error_deg_head_aligned"),
                         "centre_mm_head": r.get("position_error_mm_head_aligned")})
    return rows


def _cameras_html(rows: list) -> str:
    """The camera table of :func:`refine_report` (empty without truth cameras)."""
    import html
    if not rows:
        return ""
    cells = "".join("<tr>" + "".join(f"<td>{html.escape('' if x is None else str(x))}</td>" for x in
                                     (r["cameras"], r["view"], r["rotation_deg"], r["centre_mm"],
                                      r["rotation_deg_head"], r["centre_mm_head"])) + "</tr>" for r in rows)
    return ("<h2>Cameras against the truth</h2><p>Aligned (<code>mitsuface align</code>) and final "
            "(the last outer iteration's) cameras: rotation error (deg) and camera-centre error (mm), "
            "raw and relative to the head they belong to (aligned: the fitted head; final: the "
            "refined mesh; <code>mitsuface evaluate --run</code>).</p><table><tr><th>cameras</th>"
            "<th>view</th><th>rotation</th><th>centre</th><th>rotation rel. head</th>"
            f"<th>centre rel. head</th></tr>{cells}</table>")


def refine_report(run, truth, out_html, title: str = "mitsuface refine", per_outer: bool = False) -> dict:
    """HTML report of a finished refine run on a synthetic subject with truth.

    run: the refine run folder; truth: the subject's ``truth/`` folder (or the subject folder);
    out_html: the report path. Scan-to-mesh errors (``evaluate_cli``, face crop, per region) of
    the start mesh and the final mesh (``per_outer``: of every outer iteration's mesh);
    per-vertex error maps of the start and the final mesh (front and side, on the truth mesh:
    :func:`~mitsuface.evaluate.error_heatmap`) as PNGs beside the HTML, with the side-by-side renders of the last outer iteration; the aligned
    and final cameras' errors when the truth has cameras (:func:`_report_cameras`). Returns the
    numbers written (also ``<out_html stem>.json``).
    """
    import html
    from mitsuface.evaluate import evaluate_cli
    run, truth, out_html = Path(run), Path(truth), Path(out_html)
    if (truth / "truth").is_dir():
        truth = truth / "truth"
    log_file = run / "log.json"
    if not log_file.is_file():
        raise InputError(f"'{run}': not a finished refine run (no log.json)")
    log = json.loads(log_file.read_text())
    folder = out_html.parent
    folder.mkdir(parents=True, exist_ok=True)
    stem = out_html.stem
    outers = log["outer"] if per_outer else log["outer"][-1:]
    meshes = [("start", run / log["start_mesh"])] + \
        [(f"outer {o['outer']}", run / o["mesh"]) for o in outers]
    rows, maps = [], {}
    for i, (name, path) in enumerate(meshes):
        heat = None
        if i in (0, len(meshes) - 1):
            heat = folder / f"{stem}_error_{'before' if i == 0 else 'after'}.png"
        res = evaluate_cli(path, truth, heatmap_png=heat)
        if heat is not None:
            maps["before" if i == 0 else "after"] = heat.name
        row = {"mesh": name}
        for key, g in (("", res["geometry"]), ("visible_", res.get("geometry_visible"))):
            if g is not None:   # "visible_": only the truth vertices a capture camera sees
                row.update({f"{key}median_mm": round(g["median_mm"], 4), f"{key}mean_mm": round(g["mean_mm"], 4),
                            f"{key}p95_mm": round(g["p95_mm"], 4),
                            f"{key}regions_median_mm": {k: round(v["median_mm"], 4)
                                                        for k, v in g["regions"].items() if v.get("n")}})
        rows.append(row)
    renders = []
    for rel in log["outer"][-1]["renders"]:
        dst = folder / f"{stem}_render_{Path(rel).name}"
        shutil.copyfile(run / rel, dst)
        renders.append(dst.name)
    cameras = _report_cameras(run, truth)
    numbers = {"errors": rows, "validity": log["validity"], "seconds_total": log["seconds_total"],
               "s_per_iter_median": log["s_per_iter_median"], "peak_rss_mib": log["peak_rss_mib"],
               "config": log["config"], "error_maps": maps, "renders": renders, "cameras": cameras}
    _json_atomic(folder / f"{stem}.json", numbers)
    regions = sorted({k for r in rows for k in r["regions_median_mm"]})
    head = "".join(f"<th>{html.escape(x)}</th>" for x in ["mesh", "median", "mean", "p95"] + regions)

    def table(key):
        return "".join("<tr>" + "".join(f"<td>{html.escape(str(x))}</td>" for x in
                                        [r["mesh"], r[f"{key}median_mm"], r[f"{key}mean_mm"], r[f"{key}p95_mm"]]
                                        + [r[f"{key}regions_median_mm"].get(k, "") for k in regions]) + "</tr>"
                       for r in rows)
    body = table("")
    visible = ("" if "visible_median_mm" not in rows[0] else
               "<p>The same on the visible surface only (the truth vertices that one of the capture's "
               "cameras sees; the truth mesh also holds teeth, tongue, the eyelids' inner sides and "
               f"the skin under the chin, which no photo shows):</p><table><tr>{head}</tr>{table('visible_')}</table>")
    v = log["validity"]
    doc = f"""<!doctype html><html><head><meta charset="utf-8"><title>{html.escape(title)}</title>
<style>body{{font-family:sans-serif;margin:2em}}td,th{{padding:2px 8px;text-align:right}}
table{{border-collapse:collapse}}tr:nth-child(even){{background:#eee}}img{{max-width:100%}}</style></head><body>
<h1>{html.escape(title)}</h1>
<p>Run <code>{html.escape(str(run))}</code>, truth <code>{html.escape(str(truth))}</code>.
Scan-to-mesh error (mm, face crop, truth points to the mesh; <code>mitsuface evaluate</code>):</p>
<table><tr>{head}</tr>{body}</table>
{visible}
<p>Outer iterations {len(log['outer'])} ({html.escape(', '.join('+'.join(o['views']) for o in log['outer']))}),
{log['config']['iters']} Adam steps each at {log['config']['size']} px;
{log['s_per_iter_median']} s per iteration (median), {log['seconds_total']} s in all, peak memory
{log['peak_rss_mib']} MiB. Final mesh: {v['flipped_triangles']} flipped triangles (vs the start),
{v['new_self_intersecting_pairs']} new self-intersecting triangle pairs
({v['self_intersecting_pairs']} in all, {v['self_intersecting_pairs_start']} already in the start mesh);
{v.get('self_intersecting_pairs_within_parts', '?')} of them within one part (a surface crossing itself),
{v.get('pairs_between_parts', '?')} between separate parts of the mesh ({v.get('parts', '?')} parts, e.g. the eyeballs and teeth against the skin).</p>
{_cameras_html(cameras)}
<h2>Error maps (per truth vertex, 0–3 mm)</h2>
<p>Before (start: template fitted to the landmarks)</p><img src="{maps.get('before', '')}">
<p>After (final mesh)</p><img src="{maps.get('after', '')}">
<h2>Last outer iteration: photo | before | after | |after − photo| ×4 (face pixels)</h2>
{''.join(f'<p><img src="{r}"></p>' for r in renders)}
</body></html>
"""
    tmp = out_html.with_name(f".{out_html.name}.tmp")
    tmp.write_text(doc)
    os.replace(tmp, out_html)
    return numbers


#: `make demo`'s refinement: one synthetic subject (a seed not used in development or in
#: benchmarks/refine.py) at 512 px with its dual-camera second images (metric scale and per-view
#: stereo depth, :mod:`mitsuface.metric_scale`), three views, refined with the preset measured
#: best on held-out subjects, ``scenes/refine_xview.toml`` (README: geometry refinement), on
#: those three views (the preset's ``views`` lists all five since session 22); about
#: 2 minutes on 2 cores. (Before 2026-12-13: 256 px, no stereo, the paper's loss set at 160 px,
#: 2 × 10 steps, which made this subject worse: 0.6185 → 0.6494 mm.)
DEMO_SUBJECT = {"seed": 31, "size": 512, "spp": 16, "views": ("front", "left45", "right45"),
                "stereo": True}
DEMO_CONFIG = DEFAULT_CONFIG.with_name("refine_xview.toml")
