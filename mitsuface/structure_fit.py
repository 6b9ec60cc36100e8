"""The aligned head fitted to the photos' own surface (paper §3: "fit the template … plus
displacements D"), after the cameras are bundle-adjusted.

`mitsuface align` fits the template's identity N to landmarks and region outlines and then
bundle-adjusts the cameras on the cross-view flow (:mod:`mitsuface.xview_bundle`). The bundle's
correspondences, triangulated with its final cameras, are a multi-view reconstruction of the
visible face (the *structure* Y, (P, 3) m in the head frame); the identity-fitted head is a
different shape, and a camera pose relative to a head is only as right as that head: on the
synthetic subjects most of the alignment's camera-centre error is one turn of the identity head
against the truth that all views share (README "Where the remaining camera error lies").

This stage keeps the cameras and moves the head onto Y: per-vertex displacements D (V, 3) m
minimise

    E(D) = 1/M Σ_i (n_i · (Σ_j b_ij (X_j + D_j) − y_i))²  +  λ ‖L D‖²  +  λ ε ‖D‖²

(y_i the structure points, M of them after the worst ``trim`` fraction of closest-point matches
is dropped; b_ij, n_i the barycentrics and face normal of y_i's closest point on the current
surface X + D; L the uniform graph Laplacian of the mesh, so D is smooth and the far parts of the
head follow the face), re-matched and solved again ``iters`` times (a sparse linear solve each).
Parts the photos cannot see (the mouth interior: teeth, tongue; the eyeballs) then take the
Gaussian-weighted D of the nearby skin (:func:`carry_inner`), so they move with the face
instead of staying behind, and the refinement's repair
(:func:`mitsuface.resolve_intersections.resolve_intersections`, against the identity head)
moves them rigidly with the skin and undoes flipped triangles and new self-intersections
(:func:`finish_head`). In this first pass nothing else changes: the cameras, the identity
weights and the lighting are those of the alignment.

The cross-view flow the bundle rests on is computed through the head it is given: photo j
projected onto that head and rendered from camera k, then matched to photo k. Where the head's
relief is wrong the match is biased with it, and the bundle turns the cameras to fit (on seed
107 with the truth cameras as the start, one bundle round on the identity head moved the
front–left45 relative rotation by 0.51°, on the truth mesh by 0.05°, on this stage's head by
0.14°; without the bundle's mesh prior the same 0.51°: the bias is in the correspondences, not
the prior; session 28: an iterated or one-mask flow, :data:`mitsuface.cross_view.FLOW_SETTINGS`,
:data:`mitsuface.cross_view.CONTRAST_MASKS`, takes that round to 0.16 / 0.11°, yet gave no better
head here, README). So a further pass (``passes`` > 1) solves the bundle again on the head of the pass
before (:func:`rebundle_on_head`), triangulates the structure with those cameras on that head
and fits D again from the identity head. ``RUN/head.ply`` is the displaced head (``head.obj`` with the
template's UVs, ``head_displacement.npy`` its D, ``head_fit.json`` the log); the evaluation
measures the cameras relative to it when the run has one (:func:`mitsuface.evaluate.head_gauge`).

Measured: README "The head fitted to the bundle's structure".
"""
from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

#: λ, ε, re-matching iterations, trimmed fraction and the structure points used (a fixed random
#: subset): chosen on the development seed 95 alone, before the inner parts were carried and
#: repaired (front camera centre in the scan frame: λ 1 / 0.01 / 1e-4 with 6 re-matches 8.8 / 5.8
#: / 4.8 mm; λ 1e-4 / 1e-6 with 12: 4.7 / 5.2 mm).
LAMBDA, EPS, ITERS, TRIM, POINTS = 1e-4, 1e-4, 12, 0.1, 40000
#: Passes of bundle → structure → fit (the first on the alignment's own bundle; every further
#: one re-bundles the cameras on the previous pass's head, :func:`rebundle_on_head`, one round).
#: Two since session 27: face-crop median of head.ply on 95 + 100–109 0.335 → 0.300 mm (lower on
#: 11 of 11), camera centre in the scan frame front / L45 / R45 3.3 / 3.1 / 3.1 → 2.7 / 2.7 /
#: 2.8 mm; fresh 110–113 0.388 → 0.346 mm (3 of 4), 4.6 / 3.8 / 4.9 → 3.3 / 3.0 / 4.0 mm; the
#: vertex-matched frame mixed (README "A second pass: the cameras re-bundled on head.ply").
PASSES, REBUNDLE_ROUNDS = 2, 1
#: Template regions no photo sees the surface of, and the Gaussian σ (m) over the skin D they take.
INNER_REGIONS, INNER_SIGMA = ("mouth_interior", "eye_left", "eye_right"), 0.010


def uniform_laplacian(faces: np.ndarray, n: int):
    """(n, n) sparse I − A/deg of the mesh's edge graph (the refinement's uniform one-ring,
    :func:`mitsuface.refine_geometry.one_ring`, in float64; isolated vertices: zero rows)."""
    import scipy.sparse as sp
    from mitsuface.refine_geometry import one_ring
    ring = one_ring(faces, n)
    deg = np.bincount(ring.rows, minlength=n).astype(np.float64)
    w = sp.csr_matrix((1.0 / deg[ring.rows], (ring.rows, ring.cols)), (n, n))
    return sp.diags((deg > 0).astype(float)) @ (sp.eye(n, format="csr") - w)


def barycentrics(p: np.ndarray, tri: np.ndarray) -> np.ndarray:
    """(N, 3) barycentric coordinates of points p (N, 3) in triangles tri (N, 3, 3)."""
    a = tri[:, 0]
    v0, v1, v2 = tri[:, 1] - a, tri[:, 2] - a, p - a
    d00, d01, d11 = (v0 * v0).sum(1), (v0 * v1).sum(1), (v1 * v1).sum(1)
    d20, d21 = (v2 * v0).sum(1), (v2 * v1).sum(1)
    den = d00 * d11 - d01 ** 2
    den = np.where(np.abs(den) > 1e-30, den, 1e-30)
    v = (d11 * d20 - d01 * d21) / den
    w = (d00 * d21 - d01 * d20) / den
    return np.stack([1.0 - v - w, v, w], 1)


def fit_displacements(vertices, faces, points, lam: float = LAMBDA, eps: float = EPS,
                      iters: int = ITERS, trim: float = TRIM, max_points: int = POINTS,
                      seed: int = 0, progress: bool = False) -> tuple:
    """D (V, 3) m minimising E(D) of the module docstring for the mesh (vertices (V, 3) m, faces
    (F, 3)) and the structure ``points`` (P, 3) m (non-finite rows dropped; at most
    ``max_points``, a fixed random subset; ``progress``: a bar over the iterations). Returns
    ``(D, log)``: log per iteration the median and 90th-percentile point-to-surface distance
    (mm) before that iteration's solve."""
    import scipy.sparse as sp
    from scipy.sparse.linalg import spsolve
    from tqdm import tqdm
    from mitsuface.evaluate import SurfaceIndex
    X0 = np.asarray(vertices, np.float64)
    F = np.asarray(faces, np.int64)
    Y = np.asarray(points, np.float64)
    Y = Y[np.all(np.isfinite(Y), 1)]
    if len(Y) < 100:
        raise ValueError(f"fit_displacements(): {len(Y)} finite structure points (need >= 100)")
    if len(Y) > max_points:
        Y = Y[np.random.default_rng(seed).choice(len(Y), max_points, replace=False)]
    n = len(X0)
    L3 = sp.kron(uniform_laplacian(F, n), sp.eye(3)).tocsr()
    reg = (L3.T @ L3) * lam + sp.eye(3 * n) * (eps * lam)
    D = np.zeros_like(X0)
    log = []
    for _ in tqdm(range(int(iters)), desc="head onto structure", unit="iter", leave=False,
                  disable=not progress):
        X = X0 + D
        index = SurfaceIndex(X, F)
        p, d, fi = index.closest(Y)
        log.append({"median_mm": round(float(np.median(d)) * 1e3, 4),
                    "p90_mm": round(float(np.quantile(d, 0.9)) * 1e3, 4)})
        keep = d <= np.quantile(d, 1.0 - trim) if trim > 0 else np.ones(len(d), bool)
        y, p, fk = Y[keep], p[keep], fi[keep]
        nrm, b = index.face_normals[fk], barycentrics(p, X[F[fk]])
        m = len(y)
        cols = (3 * F[fk][:, :, None] + np.arange(3)).reshape(m, 9)
        vals = (b[:, :, None] * nrm[:, None, :]).reshape(m, 9)
        A = sp.csr_matrix((vals.ravel(), (np.repeat(np.arange(m), 9), cols.ravel())), (m, 3 * n))
        rhs = (nrm * (y - np.einsum("mk,mkj->mj", b, X0[F[fk]]))).sum(1)
        D = spsolve(((A.T @ A) / m + reg).tocsc(), (A.T @ rhs) / m).reshape(n, 3)
    return D, log


def carry_inner(vertices, D, inner: np.ndarray, sigma: float = INNER_SIGMA, k: int = 64) -> np.ndarray:
    """D with the rows of the ``inner`` (V,) bool vertices replaced by the Gaussian-weighted
    (σ ``sigma`` m, ``k`` nearest) mean D of the other vertices, by rest position."""
    from scipy.spatial import cKDTree
    X = np.asarray(vertices, np.float64)
    inner = np.asarray(inner, bool)
    out = np.array(D, np.float64)
    if not inner.any() or inner.all():
        return out
    outer = np.nonzero(~inner)[0]
    dist, idx = cKDTree(X[outer]).query(X[inner], min(k, len(outer)))
    dist, idx = dist.reshape(inner.sum(), -1), idx.reshape(inner.sum(), -1)
    w = np.exp(-0.5 * (dist / sigma) ** 2)
    w = np.where(w.sum(1, keepdims=True) > 1e-300, w, (dist == dist[:, :1]).astype(float))
    w /= w.sum(1, keepdims=True)
    out[inner] = np.einsum("nk,nkj->nj", w, out[outer][idx])
    return out


def inner_vertices(t, faces=None) -> np.ndarray:
    """(V,) bool: vertices of the template's :data:`INNER_REGIONS` faces."""
    F = np.asarray(t.mesh.faces if faces is None else faces)
    ids = [t.region_names.index(r) for r in INNER_REGIONS if r in t.region_names]
    mask = np.zeros(len(t.mesh.vertices), bool)
    mask[F[np.isin(np.asarray(t.region), ids)].ravel()] = True
    return mask


def bundle_structure(run: Path, capture: Path, t, mesh, progress: bool = False) -> np.ndarray:
    """Y (P, 3) m: the L_xview pairs of the alignment bundle's views, with its final cameras, on
    ``mesh`` (the fitted head), triangulated (:func:`mitsuface.refine_run._xview_pairs` at the
    bundle's size, :data:`mitsuface.pipeline.ALIGN_BUNDLE`)."""
    from dataclasses import replace
    from mitsuface.camera import Camera
    from mitsuface.pipeline import ALIGN_BUNDLE
    from mitsuface.refine_run import RefineConfig, _flow_views, _load_photos, _xview_pairs
    run = Path(run)
    views = json.loads((run / "bundle.json").read_text())["bundled_views"]
    cams = {v: Camera.from_json((run / "poses" / f"{v}.json").read_text()) for v in views}
    photos = _load_photos(run, Path(capture), views)
    cfg = replace(RefineConfig(), views=list(views), front=views[0] if "front" not in views
                  else "front", **ALIGN_BUNDLE)
    small, bcfg = _flow_views(views, cams, photos, cfg, cfg.xview_bundle_size)
    pairs, _ = _xview_pairs(mesh, views, small, bcfg, progress, 0)
    return np.concatenate([p.points for p in pairs]) if pairs else np.zeros((0, 3))


def _bundled(run: Path) -> list | None:
    b = run / "bundle.json"
    return json.loads(b.read_text()).get("bundled_views") if b.is_file() else None


def rebundle_on_head(run: Path, capture: Path, t, head, identity, progress: bool = False) -> dict:
    """The alignment's bundle solved again (:func:`mitsuface.refine_run.settle_cameras`,
    :data:`mitsuface.pipeline.ALIGN_BUNDLE` with :data:`REBUNDLE_ROUNDS` rounds) from the
    bundled poses of ``RUN/poses`` on ``head`` (the head moved onto the first bundle's structure,
    closer to the subject than the identity head whose wrong relief biases the cross-view flow
    and so the cameras; module docstring), the new poses written with their render segmentations
    and overlays (:func:`mitsuface.pipeline.write_bundled_poses`, of ``identity``, the identity
    head, as the first bundle's). Returns the bundle's log (rounds, re-gauge)."""
    from dataclasses import replace
    from mitsuface.camera import Camera
    from mitsuface.pipeline import ALIGN_BUNDLE, write_bundled_poses
    from mitsuface.refine_run import RefineConfig, _load_photos, settle_cameras
    views = _bundled(run)
    cams = {v: Camera.from_json((run / "poses" / f"{v}.json").read_text()) for v in views}
    photos = _load_photos(run, Path(capture), views)
    cfg = replace(RefineConfig(), views=list(views), front=views[0] if "front" not in views
                  else "front", **{**ALIGN_BUNDLE, "xview_bundle_rounds": REBUNDLE_ROUNDS})
    new, info = settle_cameras(head, views, cams, photos, cfg, progress, 1)
    write_bundled_poses(run, t, identity, new, photos)
    return {"rounds": info.get("rounds"),
            "regauge": {k: v for k, v in (info.get("regauge") or {}).items()
                        if isinstance(v, (int, float, str, bool))}}


def fit_head_to_structure(run, capture, t, progress: bool = False, passes: int | None = None) -> dict:
    """``RUN/head.ply`` (the fitted head + D, :func:`fit_displacements`, made by
    :func:`finish_head`) and ``RUN/head_fit.json``, for a bundled alignment run (``bundle.json``
    with ``bundled_views``); kept when ``head_fit.json`` exists (resumable). With ``passes`` > 1
    (default :data:`PASSES`) each further pass re-bundles the cameras on the head of the pass
    before (:func:`rebundle_on_head`; the first bundle's poses are kept in ``RUN/poses_bundle/``,
    and every later try, unfinished or with other passes, starts again from them), triangulates
    the structure with the new cameras on that head and fits D again from the identity head
    (:func:`further_pass`). Returns the log
    (``{"skipped": why}`` when the run has no bundle)."""
    import os
    import shutil
    from mitsuface.project_photons import fitted_head
    run = Path(run)
    passes = PASSES if passes is None else int(passes)
    logf = run / "head_fit.json"
    if logf.is_file():
        return json.loads(logf.read_text())
    views = _bundled(run)
    if views is None:
        return {"skipped": "no bundle"}
    kept = run / "poses_bundle"
    if passes > 1 or kept.is_dir():
        kept.mkdir(exist_ok=True)
        for v in views:
            src, dst = (kept / f"{v}.json", run / "poses" / f"{v}.json")
            if src.is_file():   # an earlier try re-bundled the poses: start again from the bundle's
                shutil.copyfile(src, dst.with_suffix(".tmp"))
                os.replace(dst.with_suffix(".tmp"), dst)
            else:
                shutil.copyfile(dst, src.with_suffix(".tmp"))
                os.replace(src.with_suffix(".tmp"), src)
    t0 = time.time()
    head = fitted_head(run, t)
    Y = bundle_structure(run, capture, t, head, progress)
    finite = int(np.isfinite(Y).all(1).sum())
    if finite < 100:
        return {"skipped": f"{finite} finite structure points"}
    t1 = time.time()
    D, log = fit_displacements(head.vertices, head.faces, Y, progress=progress)
    info = {"points": finite, "iterations": log,
            "seconds": {"structure": round(t1 - t0, 1), "fit": round(time.time() - t1, 1)}}
    for _ in range(1, passes):
        D, rec = further_pass(run, capture, t, head, finished_head(t, head, D)[0], progress)
        info.setdefault("passes", []).append(rec)
    return finish_head(run, t, head, D, info)


def further_pass(run, capture, t, head, moved, progress: bool = False) -> tuple:
    """One further pass: the cameras re-bundled on ``moved`` (the previous pass's finished head,
    :func:`rebundle_on_head`, poses written), the structure triangulated with them on ``moved``
    and D (V, 3) m fitted again from ``head`` (the identity head). Returns ``(D, log)``."""
    run = Path(run)
    t0 = time.time()
    rb = rebundle_on_head(run, capture, t, moved, head, progress)
    t1 = time.time()
    Y = bundle_structure(run, capture, t, moved, progress)
    t2 = time.time()
    D, log = fit_displacements(head.vertices, head.faces, Y, progress=progress)
    return D, {**rb, "points": int(np.isfinite(Y).all(1).sum()), "iterations": log,
               "seconds": {"bundle": round(t1 - t0, 1), "structure": round(t2 - t1, 1),
                           "fit": round(time.time() - t2, 1)}}


def finished_head(t, head, D) -> tuple:
    """``(mesh, D, repair info)``: ``head`` (the identity-fitted head) + D (V, 3) m with the inner
    parts carried (:func:`carry_inner`) and then
    :func:`mitsuface.resolve_intersections.resolve_intersections` against ``head`` (teeth,
    tongue and eyeballs moved rigidly with the skin around them, flipped triangles and new
    self-intersections repaired or blended back to ``head``); D the final displacement."""
    from mitsuface.mesh_validity import self_intersecting_pairs
    from mitsuface.resolve_intersections import resolve_intersections
    D = carry_inner(head.vertices, D, inner_vertices(t, head.faces))
    moved = head.with_vertices((head.vertices + D).astype(np.float32))
    fixed, repair = resolve_intersections(moved, head, t, self_intersecting_pairs(head))
    return fixed, np.asarray(fixed.vertices, np.float64) - np.asarray(head.vertices, np.float64), repair


def finish_head(run, t, head, D, info: dict) -> dict:
    """The fitted D (V, 3) m of ``head`` (the identity-fitted head) made into ``RUN/head.ply``
    (:func:`finished_head`), written atomically with ``head.obj``, ``head_displacement.npy`` (the
    final D) and ``head_fit.json`` (``info`` plus settings, the repair's counts and how far the
    head moved). Returns that log."""
    import os
    import tempfile
    from mitsuface.pipeline import _write_json_atomic
    from mitsuface.synth import write_mesh_files
    run = Path(run)
    t2 = time.time()
    fixed, D, repair = finished_head(t, head, D)
    dist = np.linalg.norm(D, axis=1) * 1e3
    with tempfile.TemporaryDirectory(dir=run) as tmp:   # head.ply / head.obj, atomically
        write_mesh_files(fixed, Path(tmp), "head")
        np.save(Path(tmp) / "head_displacement.npy", D.astype(np.float32))
        for name in ("head.ply", "head.obj", "head_displacement.npy"):
            os.replace(Path(tmp) / name, run / name)
    info = {**info,
            "settings": {"lambda": LAMBDA, "eps": EPS, "iters": ITERS, "trim": TRIM,
                         "passes": len(info.get("passes", ())) + 1, "rebundle_rounds": REBUNDLE_ROUNDS,
                         "max_points": POINTS, "inner_regions": list(INNER_REGIONS),
                         "inner_sigma_m": INNER_SIGMA},
            "repair": {k: v for k, v in repair.items() if isinstance(v, (int, float, str, bool))},
            "moved_mm": {"median": round(float(np.median(dist)), 3),
                         "p95": round(float(np.quantile(dist, 0.95)), 3),
                         "max": round(float(dist.max()), 3)}}
    info["seconds"] = {**info.get("seconds", {}), "repair": round(time.time() - t2, 1)}
    _write_json_atomic(run / "head_fit.json", info)
    return info
