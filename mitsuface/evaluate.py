"""Evaluate a reconstructed head against ground truth: geometry (scan-to-mesh) and albedo.

Pure numpy / scipy / trimesh (no rendering). Conventions follow :mod:`mitsuface.types`:
metres, +Y up, the face looks along +Z; "left" is the subject's left (+X).

Geometry protocol (NoW-style, Sanyal et al. 2019, §"NoW benchmark"):

1. optional rigid (or similarity) alignment of the prediction on corresponding 3D landmarks
   (Kabsch / Umeyama, :func:`align_rigid_landmarks`);
2. rigid point-to-plane ICP of the prediction surface onto the truth vertices inside the
   face crop, trimming the worst 10 % of correspondences each iteration (:func:`icp`);
3. the *unsigned* distance from every truth vertex in the face crop (a sphere of 95 mm around
   the nose tip, :func:`face_crop`) to the predicted **surface** (exact closest point on
   triangles, :func:`scan_to_mesh`), summarised as median / mean / std / p95 in millimetres,
   also per evaluation region (:func:`evaluation_regions`).

A NoW scan holds only the surface its scanner saw; the synthetic truth mesh also holds what no
camera sees (teeth, tongue and mouth bag, the eyelids' inner sides, the eyeballs behind the
lids, under the chin): 47 % of seed 107's face-crop vertices. The *visible-surface* variant
(``visible=`` of :func:`geometry_errors`; ``"geometry_visible"`` of :func:`evaluate_cli` when
the truth folder has its cameras, ``views.json``) runs steps 2–3 on the truth vertices that at
least one of the capture's own cameras sees (:func:`visible_vertices`): the scan those photos
amount to. Both are reported; ``"geometry"`` stays the all-vertex protocol.

The transform always maps the *prediction* into the truth frame:
``aligned_pred = s · pred @ R.T + t``.

Texture protocol (:func:`evaluate_texture`): albedo is only known up to a global scale, so one
per-channel gain is fitted by least squares, then CIEDE2000 (linear sRGB → XYZ → CIELAB, D65)
and PSNR (on sRGB-encoded values in [0, 1]) are computed over the masked texels.

All result dicts hold plain Python floats / ints / lists (JSON-serialisable).
"""
from __future__ import annotations

import json
import os
import re
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from mitsuface.errors import InputError
from mitsuface.types import REGION_NAMES, Mesh

#: NoW face-crop radius around the nose tip, metres.
CROP_RADIUS = 0.095
#: A truth vertex is seen by a camera if that camera's ray through its projection hits nothing
#: nearer to the camera than the vertex less this (metres; :func:`visible_vertices`).
VISIBLE_TOL_M = 5e-4
#: Sub-pixel offset of the extra occlusion rays of :func:`visible_vertices` (px).
_JITTER_PX = 0.02
#: Evaluation regions reported by :func:`evaluate_geometry` (see :func:`evaluation_regions`).
EVAL_REGIONS = ("central_face", "nose", "mouth", "cheeks_side", "jaw_profile", "ears")
#: PSNR reported when the masked texels are identical (MSE = 0), dB.
PSNR_CAP_DB = 100.0


# ---------------------------------------------------------------------------------------------
# Boundary validation
# ---------------------------------------------------------------------------------------------
def _mesh_arrays(mesh, what: str):
    """(V, 3) float64 vertices and (F, 3) int64 faces of a Mesh / trimesh / (V, F) pair."""
    if isinstance(mesh, tuple):
        v, f = mesh
    else:
        v, f = getattr(mesh, "vertices", None), getattr(mesh, "faces", None)
    if v is None or f is None:
        raise InputError(f"{what}: expected a mesh with vertices and faces, got {type(mesh).__name__}")
    v = np.asarray(v, np.float64)
    f = np.asarray(f)
    if v.ndim != 2 or v.shape[1] != 3:
        raise InputError(f"{what}: expected (V, 3) vertices, got {v.shape}")
    if v.shape[0] == 0 or f.size == 0:
        raise InputError(f"{what}: mesh is empty ({v.shape[0]} vertices, {len(f)} faces)")
    if f.ndim != 2 or f.shape[1] != 3:
        raise InputError(f"{what}: expected (F, 3) triangle faces, got {f.shape}")
    f = f.astype(np.int64)
    if f.min() < 0 or f.max() >= v.shape[0]:
        raise InputError(f"{what}: face indices out of range [0, {v.shape[0]})")
    if not np.isfinite(v).all():
        raise InputError(f"{what}: vertices contain NaN or inf")
    return v, f


def _points(p, what: str, n: int | None = None) -> np.ndarray:
    p = np.asarray(p, np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise InputError(f"{what}: expected (N, 3) points, got {p.shape}")
    if p.shape[0] == 0:
        raise InputError(f"{what}: no points")
    if n is not None and p.shape[0] != n:
        raise InputError(f"{what}: expected {n} points, got {p.shape[0]}")
    if not np.isfinite(p).all():
        raise InputError(f"{what}: points contain NaN or inf")
    return p


# ---------------------------------------------------------------------------------------------
# Rigid alignment
# ---------------------------------------------------------------------------------------------
def align_rigid_landmarks(pred_pts, truth_pts, scale: bool = False):
    """Least-squares rigid / similarity transform taking ``pred_pts`` onto ``truth_pts``.

    Umeyama (1991), eq. 40–42: with centred X = P − μ_P, Y = Q − μ_Q and Σ = Yᵀ X / L = U D Vᵀ,
    ``R = U S Vᵀ`` (S = diag(1, 1, sign det(U Vᵀ))), ``s = tr(D S) / σ²_P``, ``t = μ_Q − s R μ_P``.

    pred_pts, truth_pts: (L, 3) corresponding points, metres, L ≥ 3, not collinear.
    Returns ``(R (3, 3), t (3,))``, or ``(R, t, s)`` when ``scale`` is True, such that
    ``truth ≈ s · pred @ R.T + t``.
    """
    P = _points(pred_pts, "align_rigid_landmarks(): pred_pts")
    Q = _points(truth_pts, "align_rigid_landmarks(): truth_pts", P.shape[0])
    if P.shape[0] < 3:
        raise InputError(f"align_rigid_landmarks(): need at least 3 landmarks, got {P.shape[0]}")
    mu_p, mu_q = P.mean(0), Q.mean(0)
    X, Y = P - mu_p, Q - mu_q
    U, D, Vt = np.linalg.svd(Y.T @ X / len(P))
    if D[1] <= 1e-12 * max(D[0], 1e-300):
        raise InputError("align_rigid_landmarks(): landmarks are collinear or coincident")
    S = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt)) or 1.0])
    R = U @ S @ Vt
    s = float(np.sum(D * np.diag(S)) / np.mean(np.sum(X * X, 1))) if scale else 1.0
    t = mu_q - s * R @ mu_p
    return (R, t, s) if scale else (R, t)


# ---------------------------------------------------------------------------------------------
# Exact point-to-surface distance
# ---------------------------------------------------------------------------------------------
def _closest_on_triangles(p, a, b, c):
    """Closest point to p on triangle (a, b, c), row-wise; all (M, 3) float64.

    Ericson, *Real-Time Collision Detection* §5.1.5 (Voronoi regions of vertices, edges, face).
    """
    ab, ac, ap = b - a, c - a, p - a
    d1, d2 = np.einsum("ij,ij->i", ab, ap), np.einsum("ij,ij->i", ac, ap)
    bp = p - b
    d3, d4 = np.einsum("ij,ij->i", ab, bp), np.einsum("ij,ij->i", ac, bp)
    cp = p - c
    d5, d6 = np.einsum("ij,ij->i", ab, cp), np.einsum("ij,ij->i", ac, cp)
    va, vb, vc = d3 * d6 - d5 * d4, d5 * d2 - d1 * d6, d1 * d4 - d3 * d2

    def div(n, d):
        return n / np.where(np.abs(d) > 1e-300, d, 1e-300)

    # interior of the face (default), then override by edge / vertex regions
    den = va + vb + vc
    v, w = div(vb, den), div(vc, den)
    out = a + ab * v[:, None] + ac * w[:, None]
    done = np.zeros(len(p), bool)
    cases = (
        (d1 <= 0) & (d2 <= 0), lambda m: a[m],                                          # vertex A
        (d3 >= 0) & (d4 <= d3), lambda m: b[m],                                         # vertex B
        (d6 >= 0) & (d5 <= d6), lambda m: c[m],                                         # vertex C
        (vc <= 0) & (d1 >= 0) & (d3 <= 0),
        lambda m: a[m] + ab[m] * div(d1[m], d1[m] - d3[m])[:, None],                    # edge AB
        (vb <= 0) & (d2 >= 0) & (d6 <= 0),
        lambda m: a[m] + ac[m] * div(d2[m], d2[m] - d6[m])[:, None],                    # edge AC
        (va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0),
        lambda m: b[m] + (c[m] - b[m]) * div(d4[m] - d3[m],
                                             (d4[m] - d3[m]) + (d5[m] - d6[m]))[:, None],  # BC
    )
    for cond, fn in zip(cases[::2], cases[1::2]):
        m = cond & ~done
        if m.any():
            out[m] = fn(m)
            done |= m
    return out


class SurfaceIndex:
    """Exact closest-point queries on a fixed triangle mesh.

    Candidate triangles come from KD-trees over triangle centroids: if the k nearest
    centroids give an upper bound ``u`` on the distance, a triangle f (centroid ``c_f``,
    centroid-to-corner radius ``r_f``) can hold the closest point only if
    ``|p − c_f| − r_f ≤ u``. Triangles are binned by ``r_f`` (powers of two) with one tree per
    bin, so a few large triangles do not widen the search around the small ones. The result
    is exact (up to float64 round-off) for any tessellation.
    """

    def __init__(self, vertices, faces):
        v, f = _mesh_arrays((vertices, faces), "SurfaceIndex")
        self.tri = v[f]                                                  # (F, 3, 3)
        self.centroid = self.tri.mean(1)
        self.radius = np.linalg.norm(self.tri - self.centroid[:, None], axis=2).max(1)
        n = np.cross(self.tri[:, 1] - self.tri[:, 0], self.tri[:, 2] - self.tri[:, 0])
        self.face_normals = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
        self.tree = cKDTree(self.centroid)
        level = np.floor(np.log2(np.maximum(self.radius, 1e-12))).astype(np.int64)
        self.bins = []                                   # (face ids, tree, max radius)
        for lv in np.unique(level):
            ids = np.nonzero(level == lv)[0]
            self.bins.append((ids, cKDTree(self.centroid[ids]), float(self.radius[ids].max())))

    def _exact(self, p, fi):
        t = self.tri[fi]
        q = _closest_on_triangles(p, t[:, 0], t[:, 1], t[:, 2])
        return q, np.linalg.norm(q - p, axis=1)

    def closest(self, points, max_pairs: int = 2_000_000):
        """points (N, 3) metres → (closest (N, 3), distance (N,), face index (N,))."""
        p = np.asarray(points, np.float64)
        k = min(8, len(self.tri))
        _, knn = self.tree.query(p, k)
        knn = knn.reshape(len(p), k)
        q0, d0 = self._exact(np.repeat(p, k, 0), knn.reshape(-1))
        j = d0.reshape(len(p), k).argmin(1)
        sel = np.arange(len(p)) * k + j
        best_q, best_d, best_f = q0[sel], d0[sel], knn[np.arange(len(p)), j].astype(np.int64)
        ub = best_d * (1 + 1e-9) + 1e-12
        for ids, tree, r_bin in self.bins:
            r = ub + r_bin
            csum = np.cumsum(tree.query_ball_point(p, r, return_length=True))
            start = 0
            while start < len(p):
                base = csum[start - 1] if start else 0
                stop = max(start + 1, int(np.searchsorted(csum, base + max_pairs, "right")))
                lists = tree.query_ball_point(p[start:stop], r[start:stop])
                lens = np.fromiter((len(x) for x in lists), np.int64, len(lists))
                qi = np.repeat(np.arange(start, stop), lens)
                fi = ids[np.fromiter((j for x in lists for j in x), np.int64, int(lens.sum()))]
                start = stop
                lb = np.linalg.norm(p[qi] - self.centroid[fi], axis=1) - self.radius[fi]
                keep = lb <= ub[qi]
                qi, fi = qi[keep], fi[keep]
                if not len(qi):
                    continue
                q, d = self._exact(p[qi], fi)
                order = np.lexsort((d, qi))              # per query, smallest distance first
                qi, fi, q, d = qi[order], fi[order], q[order], d[order]
                first = np.r_[True, qi[1:] != qi[:-1]]
                qi, fi, q, d = qi[first], fi[first], q[first], d[first]
                better = d < best_d[qi]
                qi = qi[better]
                best_q[qi], best_d[qi], best_f[qi] = q[better], d[better], fi[better]
        return best_q, best_d, best_f


def scan_to_mesh(truth_points, pred_vertices, pred_faces) -> np.ndarray:
    """Unsigned distance from each truth point to the predicted triangle surface.

    truth_points: (N, 3) metres; pred_vertices (V, 3) metres, pred_faces (F, 3) int, same frame.
    Returns (N,) float64 metres (exact closest point on triangles, not on vertices).

    Note on tessellation: a sphere of radius r is represented by chords inside it; the facet
    error (sagitta) is ≈ ρ²/(2r) for triangle circumradius ρ — 4.5 µm for an icosphere with
    subdivisions=6 at r = 10 cm, so "r + 1 mm vs r" measures 1.000–1.005 mm.
    """
    p = _points(truth_points, "scan_to_mesh(): truth_points")
    return SurfaceIndex(pred_vertices, pred_faces).closest(p)[1]


# ---------------------------------------------------------------------------------------------
# ICP
# ---------------------------------------------------------------------------------------------
def _rodrigues(w):
    th = float(np.linalg.norm(w))
    if th < 1e-15:
        return np.eye(3)
    k = w / th
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(th) * K + (1 - np.cos(th)) * K @ K


def icp(pred_vertices, pred_faces, truth_points, R0=None, t0=None, iters: int = 30,
        trim: float = 0.1, max_points: int = 10000, tol: float = 1e-6):
    """Rigid point-to-plane ICP of the predicted surface onto truth points.

    Works in the prediction frame: truth points are mapped by the current inverse transform
    ``G(q) = Rᵀ (q − t)``, matched to their exact closest surface point ``p`` with face normal
    ``n`` (:class:`SurfaceIndex`), the worst ``trim`` fraction of matches is dropped, and the
    linearised point-to-plane energy  E(ω, τ) = Σ ((q + ω × (q − m) + τ − p) · n)²  (Chen &
    Medioni 1992; Low 2004) is solved (slightly damped, so symmetric shapes stay put).

    pred_vertices (V, 3), pred_faces (F, 3), truth_points (N, 3): metres.
    R0 (3, 3), t0 (3,): initial transform pred → truth (identity if None).
    max_points: truth points used (a fixed random subset beyond that); tol: stop when a step
    moves the points less than ``tol`` metres (rotation × RMS spread + translation).
    Returns ``(R, t)`` with ``truth ≈ pred @ R.T + t``.
    """
    index = SurfaceIndex(pred_vertices, pred_faces)
    Q = _points(truth_points, "icp(): truth_points")
    if len(Q) > max_points:
        Q = Q[np.random.default_rng(0).choice(len(Q), max_points, replace=False)]
    R = np.eye(3) if R0 is None else np.asarray(R0, np.float64)
    t = np.zeros(3) if t0 is None else np.asarray(t0, np.float64)
    GR, Gt = R.T, -R.T @ t                                   # truth → pred frame
    for _ in range(int(iters)):
        q = Q @ GR.T + Gt
        p, d, fi = index.closest(q)
        keep = d <= np.quantile(d, 1.0 - trim) if trim > 0 else np.ones(len(d), bool)
        q, p, n = q[keep], p[keep], index.face_normals[fi[keep]]
        m = q.mean(0)
        A = np.hstack([np.cross(q - m, n), n])               # (M, 6)
        b = np.einsum("ij,ij->i", p - q, n)
        H = A.T @ A
        x = np.linalg.solve(H + 1e-9 * (np.trace(H) / 6 + 1e-30) * np.eye(6), A.T @ b)
        dR = _rodrigues(x[:3])
        GR, Gt = dR @ GR, dR @ (Gt - m) + m + x[3:]
        spread = float(np.sqrt(np.mean(np.sum((q - m) ** 2, 1))))
        if np.linalg.norm(x[:3]) * spread + np.linalg.norm(x[3:]) < tol:
            break
    R = GR.T
    return R, -R @ Gt


# ---------------------------------------------------------------------------------------------
# Crop and regions
# ---------------------------------------------------------------------------------------------
def face_crop(truth_vertices, nose_tip, radius: float = CROP_RADIUS) -> np.ndarray:
    """NoW face crop: (N,) bool, truth vertices within ``radius`` metres of the nose tip (3,)."""
    v = _points(truth_vertices, "face_crop(): truth_vertices")
    c = np.asarray(nose_tip, np.float64).reshape(3)
    return np.linalg.norm(v - c, axis=1) <= radius


def vertex_labels(faces, face_labels, n_vertices: int) -> np.ndarray:
    """Per-face labels (F,) → per-vertex labels (V,) int: the most frequent label among the
    faces around each vertex (ties: the smaller label id). Unreferenced vertices get -1."""
    f = np.asarray(faces, np.int64)
    lab = np.asarray(face_labels, np.int64)
    n_lab = int(lab.max()) + 1 if lab.size else 1
    counts = np.zeros((n_vertices, n_lab), np.int32)
    np.add.at(counts, (f.reshape(-1), np.repeat(lab, 3)), 1)
    out = counts.argmax(1)
    out[counts.sum(1) == 0] = -1
    return out


def evaluation_regions(vertex_region_labels, region_names, vertices, nose_tip) -> dict:
    """Six evaluation regions as (V,) bool masks over ``vertices``, from semantic labels.

    vertex_region_labels: (V,) int, index into ``region_names`` (e.g. :data:`REGION_NAMES`;
        per-face template labels convert with :func:`vertex_labels`); -1 = unlabelled.
    vertices: (V, 3) metres, canonical frame (+Y up, face along +Z); nose_tip (3,) metres.
    With d = vertex − nose_tip, "facial" = skin, nose, lips, brows, eyes; "in front of the
    ears" = d_z above the ears' mean d_z + 10 mm (−85 mm if no ears are labelled); "near" =
    |d| ≤ 120 mm. Definitions (regions may overlap, e.g. nose ⊂ central_face):

    * ``central_face``: facial, |d_x| ≤ 45 mm, |d| ≤ 95 mm (the NoW crop).
    * ``nose``: label nose.
    * ``mouth``: upper/lower lip, plus skin within 10 mm of a lip vertex (mouth interior
      excluded: it is hidden in a neutral scan).
    * ``jaw_profile``: the lower boundary of the face: near skin in front of the ears that is
      within 15 mm of a neck vertex, or lies more than 12 mm below the lowest lip vertex (chin).
    * ``cheeks_side``: near skin in front of the ears with |d_x| > 45 mm, not jaw_profile.
    * ``ears``: label ears.
    """
    v = _points(vertices, "evaluation_regions(): vertices")
    lab = np.asarray(vertex_region_labels, np.int64).reshape(-1)
    if lab.shape[0] != v.shape[0]:
        raise InputError(f"evaluation_regions(): {lab.shape[0]} labels for {v.shape[0]} vertices")
    names = tuple(region_names)

    def is_(*wanted):
        ids = [names.index(w) for w in wanted if w in names]
        return np.isin(lab, ids) if ids else np.zeros(len(lab), bool)

    d = v - np.asarray(nose_tip, np.float64).reshape(3)
    dist = np.linalg.norm(d, axis=1)
    skin, lips, neck, ears = is_("skin"), is_("upper_lip", "lower_lip"), is_("neck"), is_("ears")
    facial = is_("skin", "nose", "upper_lip", "lower_lip", "brow_left", "brow_right",
                 "eye_left", "eye_right")
    front = d[:, 2] > (d[ears, 2].mean() + 0.010 if ears.any() else -0.085)
    near = skin & (dist <= 0.120) & front

    def within(mask_from, radius):
        if not mask_from.any():
            return np.zeros(len(v), bool)
        dd, _ = cKDTree(v[mask_from]).query(v, distance_upper_bound=radius)
        return np.isfinite(dd)

    mouth = lips | (skin & within(lips, 0.010))
    chin = d[:, 1] < (d[lips, 1].min() - 0.012) if lips.any() else d[:, 1] < -0.050
    jaw = near & (within(neck, 0.015) | chin)
    return {
        "central_face": facial & (np.abs(d[:, 0]) <= 0.045) & (dist <= CROP_RADIUS),
        "nose": is_("nose"),
        "mouth": mouth,
        "cheeks_side": near & (np.abs(d[:, 0]) > 0.045) & ~jaw,
        "jaw_profile": jaw,
        "ears": ears,
    }


def template_regions(template, vertices=None) -> dict:
    """Evaluation regions of a :class:`~mitsuface.types.Template` (per-face ``region`` labels).

    vertices: (V, 3) metres, e.g. ``template.shape(identity)``; default the neutral mesh.
    The nose tip is the frontmost (largest z) vertex labelled nose (any vertex if none).
    """
    v = template.mesh.vertices if vertices is None else vertices
    v = _points(v, "template_regions(): vertices", template.mesh.n_vertices)
    lab = vertex_labels(template.mesh.faces, template.region, len(v))
    nose = lab == template.region_names.index("nose") if "nose" in template.region_names \
        else np.ones(len(v), bool)
    nose = nose if nose.any() else np.ones(len(v), bool)
    tip = v[nose][np.argmax(v[nose, 2])]
    return evaluation_regions(lab, template.region_names, v, tip)


# ---------------------------------------------------------------------------------------------
# Geometry evaluation
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class GeometryErrors:
    """Per-truth-vertex result of the geometry protocol.

    errors_m:  (N,) float64, metres, unsigned distance to the aligned prediction surface; NaN
               for truth vertices that were not evaluated (outside the crop and all regions).
    crop:      (N,) bool, the NoW face crop.
    regions:   name → (N,) bool evaluation masks ({} if none).
    R, t, s:   pred → truth transform (``s · pred @ R.T + t``), metres.
    nose_tip:  (3,) metres, the crop centre; crop_radius: metres.
    landmark_rmse_m: RMS landmark residual after landmark alignment (None without landmarks).
    """

    errors_m: np.ndarray
    crop: np.ndarray
    regions: dict
    R: np.ndarray
    t: np.ndarray
    s: float
    nose_tip: np.ndarray
    crop_radius: float
    landmark_rmse_m: float | None


def _stats_mm(e_m) -> dict:
    e = np.asarray(e_m, np.float64) * 1000.0
    if e.size == 0:
        return {"n": 0, "median_mm": None, "mean_mm": None, "std_mm": None, "p95_mm": None}
    return {"n": int(e.size), "median_mm": float(np.median(e)), "mean_mm": float(e.mean()),
            "std_mm": float(e.std()), "p95_mm": float(np.percentile(e, 95))}


def visible_vertices(truth_mesh, cameras, tol: float = VISIBLE_TOL_M) -> np.ndarray:
    """(V,) bool: truth vertices that at least one of ``cameras`` sees (the visible-surface
    protocol, module docstring).

    truth_mesh: :class:`Mesh` (or anything with ``vertices`` (V, 3) m / ``faces`` (F, 3));
    cameras: iterable of :class:`~mitsuface.camera.Camera` in the mesh's frame. A vertex is seen
    by a camera when it projects inside the image, in front of the camera, and the camera's ray
    through that projection (Mitsuba ray cast, :func:`mitsuface.render.raycast_pixels`) hits
    nothing nearer to the camera than the vertex less ``tol`` metres.
    """
    from mitsuface.render import raycast_pixels
    v, f = _mesh_arrays(truth_mesh, "visible_vertices(): truth_mesh")
    mesh = Mesh(v.astype(np.float32), f.astype(np.int32), np.zeros((1, 2), np.float32),
                np.zeros(f.shape, np.int32))
    seen = np.zeros(len(v), bool)
    for cam in cameras:
        z = cam.to_camera(v)[:, 2]
        with np.errstate(invalid="ignore", divide="ignore"):
            uv = cam.project(v)
        ok = (z > 0) & np.all(np.isfinite(uv), 1)
        ok &= (uv[:, 0] >= -0.5) & (uv[:, 1] >= -0.5) & (uv[:, 0] < cam.width - 0.5) \
            & (uv[:, 1] < cam.height - 0.5)
        if not ok.any():
            continue
        # nothing in front of the vertex: no first hit nearer to the camera than the vertex
        # less tol. The ray cast is not watertight (a ray through an edge or a vertex can slip
        # between its triangles), so the nearest of three rays, the second and third moved by
        # _JITTER_PX, decides: a crack loses one of them, not the occluder.
        c = cam.center
        d_hit = np.full(int(ok.sum()), np.inf)
        for off in ((0.0, 0.0), (_JITTER_PX, 0.0), (0.0, _JITTER_PX)):
            hit = raycast_pixels(mesh, cam, uv[ok] + off)
            dh = np.linalg.norm(np.nan_to_num(hit["position"], nan=np.inf) - c, axis=1)
            d_hit = np.minimum(d_hit, np.where(hit["mask"], dh, np.inf))
        seen[np.flatnonzero(ok)[d_hit >= np.linalg.norm(v[ok] - c, axis=1) - tol]] = True
    return seen


def geometry_errors(pred_mesh, truth_mesh, truth_landmarks_3d=None, pred_landmarks_3d=None,
                    truth_regions=None, nose_tip=None, crop_radius: float = CROP_RADIUS,
                    scale: bool = False, icp_iters: int = 30, visible=None) -> GeometryErrors:
    """Run the geometry protocol (module docstring) and return per-vertex errors.

    pred_mesh, truth_mesh: :class:`Mesh` (or anything with ``vertices``/``faces``), metres.
    truth_landmarks_3d, pred_landmarks_3d: (L, 3) corresponding landmarks, metres; the
        landmark alignment runs only when both are given.
    truth_regions: name → (N,) bool masks over truth vertices (e.g. :func:`evaluation_regions`).
    nose_tip: (3,) metres, crop centre; default: the frontmost (largest z) truth vertex.
    scale: fit a similarity (Umeyama scale) on the landmarks instead of a rigid transform.
    icp_iters: 0 disables ICP (with no landmarks the prediction is then used as is).
    visible: (N,) bool or None: the visible-surface protocol (:func:`visible_vertices`): the
        crop and every region keep only these truth vertices (ICP and the statistics alike).
    """
    pv, pf = _mesh_arrays(pred_mesh, "evaluate_geometry(): pred_mesh")
    tv, _ = _mesh_arrays(truth_mesh, "evaluate_geometry(): truth_mesh")
    keep = np.ones(len(tv), bool)
    if visible is not None:
        keep = np.asarray(visible, bool).reshape(-1)
        if keep.shape[0] != tv.shape[0]:
            raise InputError(f"evaluate_geometry(): visible mask has {keep.shape[0]} entries "
                             f"for {tv.shape[0]} truth vertices")
    regions = {}
    for name, m in (truth_regions or {}).items():
        m = np.asarray(m, bool).reshape(-1)
        if m.shape[0] != tv.shape[0]:
            raise InputError(f"evaluate_geometry(): region '{name}' mask has {m.shape[0]} "
                             f"entries for {tv.shape[0]} truth vertices")
        regions[name] = m & keep
    c = tv[np.argmax(tv[:, 2])] if nose_tip is None else np.asarray(nose_tip, np.float64).reshape(3)
    crop = face_crop(tv, c, crop_radius) & keep
    if not crop.any():
        raise InputError(f"evaluate_geometry(): no {'visible ' if visible is not None else ''}"
                         f"truth vertex within {crop_radius} m of the nose tip {c.tolist()}")

    R, t, s, lm_rmse = np.eye(3), np.zeros(3), 1.0, None
    if truth_landmarks_3d is not None and pred_landmarks_3d is not None:
        tl = _points(truth_landmarks_3d, "evaluate_geometry(): truth_landmarks_3d")
        pl = _points(pred_landmarks_3d, "evaluate_geometry(): pred_landmarks_3d", len(tl))
        R, t, s = align_rigid_landmarks(pl, tl, scale=True) if scale else (
            *align_rigid_landmarks(pl, tl), 1.0)
        lm_rmse = float(np.sqrt(np.mean(np.sum((s * pl @ R.T + t - tl) ** 2, 1))))
    pv = s * pv
    if icp_iters > 0:
        R, t = icp(pv, pf, tv[crop], R, t, iters=icp_iters)
    aligned = pv @ R.T + t

    evaluated = crop.copy()
    for m in regions.values():
        evaluated |= m
    errors = np.full(len(tv), np.nan)
    errors[evaluated] = SurfaceIndex(aligned, pf).closest(tv[evaluated])[1]
    return GeometryErrors(errors, crop, regions, R, t, float(s), c, float(crop_radius), lm_rmse)


def summarize_geometry(ge: GeometryErrors) -> dict:
    """JSON-ready summary of :class:`GeometryErrors` (millimetres)."""
    out = _stats_mm(ge.errors_m[ge.crop])
    out.update({
        "crop_radius_m": float(ge.crop_radius),
        "nose_tip_m": [float(x) for x in ge.nose_tip],
        "alignment": {"R": ge.R.tolist(), "t_m": [float(x) for x in ge.t], "scale": ge.s,
                      "landmark_rmse_mm": None if ge.landmark_rmse_m is None
                      else ge.landmark_rmse_m * 1000.0},
        "regions": {k: _stats_mm(ge.errors_m[m]) for k, m in ge.regions.items()},
    })
    return out


def evaluate_geometry(pred_mesh: Mesh, truth_mesh: Mesh, truth_landmarks_3d=None,
                      pred_landmarks_3d=None, truth_regions=None, **kw) -> dict:
    """Geometry metrics (module docstring): {n, median_mm, mean_mm, std_mm, p95_mm, nose_tip_m,
    alignment, regions: {name: {n, median_mm, ...}}}. Keyword options as :func:`geometry_errors`.

    Region statistics use every truth vertex of the region (not only those inside the crop,
    so the ears are measured too), after the same alignment.
    """
    ge = geometry_errors(pred_mesh, truth_mesh, truth_landmarks_3d, pred_landmarks_3d,
                         truth_regions, **kw)
    return summarize_geometry(ge)


# ---------------------------------------------------------------------------------------------
# Texture evaluation
# ---------------------------------------------------------------------------------------------
def _colour():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        import colour
    return colour


def linear_srgb_to_lab(rgb) -> np.ndarray:
    """(..., 3) linear sRGB (D65) → CIELAB (D65, L in [0, 100])."""
    colour = _colour()
    cs = colour.RGB_COLOURSPACES["sRGB"]
    xyz = colour.RGB_to_XYZ(np.maximum(rgb, 0.0), cs, apply_cctf_decoding=False)
    return colour.XYZ_to_Lab(xyz, cs.whitepoint)


def _srgb_encode(x):
    x = np.clip(x, 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)


def evaluate_texture(pred_albedo, truth_albedo, mask) -> dict:
    """Albedo metrics after a global per-channel gain.

    pred_albedo, truth_albedo: (H, W, 3) float linear RGB, same UV layout; mask: (H, W) bool.
    Gain g_c = Σ p_c t_c / Σ p_c² over masked texels (least squares, albedo scale ambiguity).
    Returns {n_texels, gain [3], delta_e2000_mean, delta_e2000_median, delta_e2000_p95,
    psnr_db} — PSNR on sRGB-encoded values clipped to [0, 1], peak 1, capped at 100 dB.
    """
    p = np.asarray(pred_albedo, np.float64)
    t = np.asarray(truth_albedo, np.float64)
    m = np.asarray(mask)
    if p.ndim != 3 or p.shape[2] != 3 or p.shape[0] * p.shape[1] == 0:
        raise InputError(f"evaluate_texture(): expected (H, W, 3) pred_albedo, got {p.shape}")
    if t.shape != p.shape:
        raise InputError(f"evaluate_texture(): truth_albedo {t.shape} must match pred {p.shape}")
    if m.shape != p.shape[:2] or m.dtype != bool:
        raise InputError(f"evaluate_texture(): expected ({p.shape[0]}, {p.shape[1]}) bool mask, "
                         f"got {m.shape} {m.dtype}")
    p, t = p[m], t[m]
    ok = np.isfinite(p).all(1) & np.isfinite(t).all(1)
    p, t = p[ok], t[ok]
    if len(p) == 0:
        raise InputError("evaluate_texture(): mask selects no finite texel")
    pp = np.sum(p * p, 0)
    if np.any(pp <= 0):
        raise InputError("evaluate_texture(): pred albedo is black in a channel under the mask")
    gain = np.sum(p * t, 0) / pp
    p = p * gain
    dE = _colour().delta_E(linear_srgb_to_lab(p), linear_srgb_to_lab(t), method="CIE 2000")
    mse = float(np.mean((_srgb_encode(p) - _srgb_encode(t)) ** 2))
    psnr = PSNR_CAP_DB if mse <= 10 ** (-PSNR_CAP_DB / 10) else float(-10 * np.log10(mse))
    return {"n_texels": int(len(p)), "gain": [float(g) for g in gain],
            "delta_e2000_mean": float(np.mean(dE)), "delta_e2000_median": float(np.median(dE)),
            "delta_e2000_p95": float(np.percentile(dE, 95)), "psnr_db": psnr}


# ---------------------------------------------------------------------------------------------
# Heat map
# ---------------------------------------------------------------------------------------------
_VIEWS = {
    # name: (image-right axis, image-up axis, towards-camera axis), orthographic
    "front": (np.array([1.0, 0, 0]), np.array([0, 1.0, 0]), np.array([0, 0, 1.0])),
    # camera on the subject's right (-X) looking +X: the face (+Z) points to the image right
    "side": (np.array([0, 0, 1.0]), np.array([0, 1.0, 0]), np.array([-1.0, 0, 0])),
}


def _write_atomic(path: Path, data: bytes):
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        tmp.write_bytes(data)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def error_heatmap(geometry, errors_mm, out_png, views=("front", "side"), vmax_mm: float = 3.0,
                  size: int = 512) -> Path:
    """PNG of per-vertex errors colour-mapped 0..``vmax_mm`` (turbo) in orthographic views.

    geometry: :class:`Mesh` / trimesh (triangles filled back to front, flat-shaded by facet
        orientation) or (N, 3) points (splatted discs), metres, canonical frame.
    errors_mm: (N,) per-vertex error in mm; NaN = not evaluated (drawn grey).
    views: subset of ("front", "side"), side = seen from the subject's right.
    Writes ``out_png`` atomically, with a labelled colour bar; returns its path.
    """
    import cv2

    if hasattr(geometry, "faces"):
        v, f = _mesh_arrays(geometry, "error_heatmap(): mesh")
    else:
        v, f = _points(geometry, "error_heatmap(): points"), None
    e = np.asarray(errors_mm, np.float64).reshape(-1)
    if e.shape[0] != v.shape[0]:
        raise InputError(f"error_heatmap(): {e.shape[0]} errors for {v.shape[0]} vertices")
    bad = [x for x in views if x not in _VIEWS]
    if bad or not views:
        raise InputError(f"error_heatmap(): unknown view(s) {bad}; known: {', '.join(_VIEWS)}")

    lo, hi = v.min(0), v.max(0)
    centre, mpp = (lo + hi) / 2, max(float((hi - lo).max()), 1e-9) / (0.9 * size)
    grey = np.array([150, 150, 150], np.float64)

    def colours(err):
        x = np.clip(np.nan_to_num(err, nan=0.0) / vmax_mm, 0, 1)
        c = cv2.applyColorMap(np.round(x * 255).astype(np.uint8).reshape(-1, 1),
                              cv2.COLORMAP_TURBO).reshape(-1, 3).astype(np.float64)
        c[~np.isfinite(err)] = grey
        return c

    panels = []
    for name in views:
        right, up, toward = _VIEWS[name]
        img = np.full((size, size, 3), 255, np.uint8)
        d = v - centre
        px = np.stack([size / 2 + d @ right / mpp, size / 2 - d @ up / mpp], 1)
        depth = d @ toward
        if f is None:
            col = colours(e)
            r = max(1, int(round(size / 300)))
            for i in np.argsort(depth):
                cv2.circle(img, (int(px[i, 0]), int(px[i, 1])), r, col[i].tolist(), -1)
        else:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)
                fe = np.nanmean(e[f], 1)                               # (F,) triangle error
            tri = v[f]
            n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
            n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
            shade = 0.35 + 0.65 * np.abs(n @ toward)
            col = colours(fe) * shade[:, None]
            pts = np.round(px[f] * 16).astype(np.int32)                # 4 fractional bits
            for i in np.argsort(depth[f].mean(1)):
                cv2.fillConvexPoly(img, pts[i], col[i].tolist(), cv2.LINE_8, 4)
        cv2.putText(img, name, (8, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (0, 0, 0), 1, cv2.LINE_AA)
        panels.append(img)

    # colour bar: vmax at the top, 0 at the bottom, ticks every mm (or 5 ticks)
    bar = np.full((size, 110, 3), 255, np.uint8)
    top, bot = 40, size - 40
    ramp = np.linspace(1, 0, bot - top)
    bar[top:bot, 10:35] = cv2.applyColorMap(np.round(ramp * 255).astype(np.uint8).reshape(-1, 1),
                                            cv2.COLORMAP_TURBO).reshape(-1, 1, 3)
    ticks = np.arange(0, vmax_mm + 1e-9, 1.0) if vmax_mm <= 6 else np.linspace(0, vmax_mm, 5)
    for tk in ticks:
        y = int(round(bot - 1 - tk / vmax_mm * (bot - top - 1)))
        cv2.line(bar, (35, y), (41, y), (0, 0, 0), 1)
        cv2.putText(bar, f"{tk:g}", (44, y + 5), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1,
                    cv2.LINE_AA)
    cv2.putText(bar, "error mm", (6, 25), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1,
                cv2.LINE_AA)
    bar[size - 28:size - 14, 10:35] = grey.astype(np.uint8)
    cv2.putText(bar, "n/a", (44, size - 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1,
                cv2.LINE_AA)
    ok, buf = cv2.imencode(".png", np.hstack(panels + [bar]))
    if not ok:
        raise RuntimeError("error_heatmap(): PNG encoding failed")
    out = Path(out_png)
    _write_atomic(out, buf.tobytes())
    return out


# ---------------------------------------------------------------------------------------------
# File-level entry point (wired to `mitsuface evaluate` by the CLI)
# ---------------------------------------------------------------------------------------------
def load_mesh_file(path) -> Mesh:
    """PLY / OBJ file → :class:`Mesh` (positions and faces; UVs kept if the file has per-vertex
    UVs, else a single dummy UV). Raises InputError naming the file when unreadable or empty."""
    import trimesh

    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: mesh file not found")
    try:
        tm = trimesh.load(str(path), force="mesh", process=False)
    except Exception as exc:  # trimesh raises many types on corrupt files
        raise InputError(f"{path}: cannot read mesh ({type(exc).__name__}: {exc})") from None
    v = np.asarray(getattr(tm, "vertices", np.zeros((0, 3))), np.float32)
    f = np.asarray(getattr(tm, "faces", np.zeros((0, 3))), np.int32).reshape(-1, 3)
    if len(v) == 0 or len(f) == 0:
        raise InputError(f"{path}: mesh is empty ({len(v)} vertices, {len(f)} faces)")
    _mesh_arrays((v, f), str(path))
    uv = getattr(getattr(tm, "visual", None), "uv", None)
    if uv is not None and len(uv) == len(v):
        return Mesh(v, f, np.asarray(uv, np.float32), f.copy())
    return Mesh(v, f, np.zeros((1, 2), np.float32), np.zeros_like(f))


def _load_landmarks(path: Path) -> np.ndarray:
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise InputError(f"{path}: cannot read landmarks JSON ({exc})") from None
    try:
        return _points(np.asarray(data, np.float64), str(path))
    except (TypeError, ValueError) as exc:
        raise InputError(f"{path}: expected a list of [x, y, z] in metres ({exc})") from None


def read_image_linear(path) -> np.ndarray:
    """EXR (linear) or 8/16-bit PNG/JPEG (sRGB, decoded) → (H, W, 3) float32 linear RGB."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: image file not found")
    if path.suffix.lower() == ".exr":
        import OpenEXR

        try:
            with OpenEXR.File(str(path)) as fh:
                ch = fh.channels()
                if "RGB" in ch or "RGBA" in ch:
                    img = np.asarray(ch.get("RGB", ch.get("RGBA")).pixels)[..., :3]
                else:
                    img = np.stack([np.asarray(ch[c].pixels) for c in "RGB"], -1)
        except Exception as exc:
            raise InputError(f"{path}: cannot read EXR ({type(exc).__name__}: {exc})") from None
        return img.astype(np.float32)
    import cv2

    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None or raw.size == 0:
        raise InputError(f"{path}: image is empty or unreadable")
    if raw.ndim == 2:
        raw = np.repeat(raw[..., None], 3, 2)
    x = raw[..., 2::-1].astype(np.float64) / np.iinfo(raw.dtype).max
    lin = np.where(x <= 0.04045, x / 12.92, ((x + 0.055) / 1.055) ** 2.4)
    return lin.astype(np.float32)


def _same_topology_landmarks(pred: Mesh, truth: Mesh, landmarks_json: Path):
    """The prediction's landmarks when it shares the truth's topology (same vertex count and
    faces, e.g. a fitted template): the truth landmark vertex ids of ``landmarks.json``."""
    if not landmarks_json.is_file() or pred.n_vertices != truth.n_vertices \
            or pred.faces.shape != truth.faces.shape or not np.array_equal(pred.faces, truth.faces):
        return None
    try:
        ids = np.asarray(json.loads(landmarks_json.read_text())["vertex_ids"], np.int64)
    except (ValueError, KeyError, TypeError):
        raise InputError(f"{landmarks_json}: expected JSON with a 'vertex_ids' list") from None
    if ids.size < 3 or ids.min() < 0 or ids.max() >= pred.n_vertices:
        raise InputError(f"{landmarks_json}: vertex_ids out of range for {pred.n_vertices} vertices")
    return pred.vertices[ids].astype(np.float64)


_VISIBLE_CACHE: dict = {}


def truth_visible(truth_dir, truth_mesh=None) -> np.ndarray | None:
    """(V,) bool :func:`visible_vertices` of ``truth_dir/mesh.ply`` from every camera of
    ``truth_dir/views.json`` (the capture's cameras: second images and a depth scan's included),
    or None without that file. Cached per process by the two files' paths and modification times."""
    from mitsuface.camera import Camera
    truth_dir = Path(truth_dir)
    vj, mf = truth_dir / "views.json", truth_dir / "mesh.ply"
    if not vj.is_file() or not mf.is_file():
        return None
    key = (str(vj.resolve()), vj.stat().st_mtime_ns, mf.stat().st_mtime_ns)
    if key not in _VISIBLE_CACHE:
        try:
            views = json.loads(vj.read_text())
            cams = [Camera.from_json(r["camera"]) for r in views.values()
                    if isinstance(r, dict) and "camera" in r]
        except (ValueError, KeyError, TypeError) as exc:
            raise InputError(f"{vj}: cannot read the truth cameras ({type(exc).__name__}: {exc})") from None
        mesh = truth_mesh if truth_mesh is not None else load_mesh_file(mf)
        _VISIBLE_CACHE.clear()
        _VISIBLE_CACHE[key] = visible_vertices(mesh, cams)
    return _VISIBLE_CACHE[key]


def evaluate_cli(pred_path, truth_dir, pred_albedo=None, pred_landmarks=None,
                 heatmap_png=None) -> dict:
    """Evaluate a prediction file against a truth folder; returns a JSON-ready dict.

    pred_path: PLY/OBJ prediction, metres, canonical frame.
    truth_dir: folder with ``mesh.ply`` (required), ``landmarks_3d.json`` (required; list of
        [x, y, z] metres), ``vertex_regions.npy`` (optional, (V,) int labels into
        :data:`REGION_NAMES`; -1 = none) and ``albedo.exr`` (required when ``pred_albedo``).
    pred_albedo: optional path to the predicted albedo (EXR linear or 8-bit sRGB PNG), same UV
        layout; resized to the truth resolution. Mask: ``albedo_mask.png`` (non-zero) if
        present, else texels where the truth albedo is finite and not black.
    pred_landmarks: optional JSON path of the predicted mesh's 3D landmarks (same order as the
        truth's). Without it, a prediction with the truth's topology uses the truth landmark
        vertex ids (``landmarks.json``); otherwise the alignment is ICP from the identity.
    heatmap_png: optional path for :func:`error_heatmap` of the truth mesh.

    With the truth cameras (``views.json``) the result also has ``"geometry_visible"``: the
    same summary under the visible-surface protocol (:func:`truth_visible`, module docstring)
    and ``"visible_fraction_of_crop"``.
    """
    truth_dir = Path(truth_dir)
    if not truth_dir.is_dir():
        raise InputError(f"{truth_dir}: truth folder not found")
    need = {"mesh": truth_dir / "mesh.ply", "landmarks": truth_dir / "landmarks_3d.json"}
    if pred_albedo is not None:
        need["albedo"] = truth_dir / "albedo.exr"
    for p in need.values():
        if not p.is_file():
            raise InputError(f"{p}: required truth file is missing")
    pred = load_mesh_file(pred_path)
    truth = load_mesh_file(need["mesh"])
    truth_lm = _load_landmarks(need["landmarks"])
    if pred_landmarks is not None:
        pred_lm = _load_landmarks(Path(pred_landmarks))
    else:
        pred_lm = _same_topology_landmarks(pred, truth, truth_dir / "landmarks.json")

    regions = None
    reg_path = truth_dir / "vertex_regions.npy"
    if reg_path.is_file():
        try:
            labels = np.load(reg_path, allow_pickle=False)
        except (OSError, ValueError) as exc:
            raise InputError(f"{reg_path}: cannot read ({exc})") from None
        if labels.shape != (truth.n_vertices,) or labels.dtype.kind not in "iu":
            raise InputError(f"{reg_path}: expected ({truth.n_vertices},) int labels, "
                             f"got {labels.shape} {labels.dtype}")
        nose = truth.vertices[np.argmax(truth.vertices[:, 2])]
        regions = evaluation_regions(labels, REGION_NAMES, truth.vertices, nose)

    ge = geometry_errors(pred, truth, truth_lm, pred_lm, regions)
    result = {"pred": str(pred_path), "truth": str(truth_dir), "geometry": summarize_geometry(ge)}
    vis = truth_visible(truth_dir, truth)
    if vis is not None and (vis & ge.crop).any():   # no camera sees the crop: all-vertex only
        gv = summarize_geometry(geometry_errors(pred, truth, truth_lm, pred_lm, regions, visible=vis))
        gv["visible_fraction_of_crop"] = round(float(vis[ge.crop].mean()), 4)
        result["geometry_visible"] = gv
    if heatmap_png is not None:
        result["heatmap_png"] = str(error_heatmap(truth, ge.errors_m * 1000.0, heatmap_png))
    if pred_albedo is not None:
        import cv2

        t_alb = read_image_linear(need["albedo"])
        p_alb = read_image_linear(pred_albedo)
        if p_alb.shape[:2] != t_alb.shape[:2]:
            p_alb = cv2.resize(p_alb, (t_alb.shape[1], t_alb.shape[0]),
                               interpolation=cv2.INTER_AREA)
        mask_path = truth_dir / "albedo_mask.png"
        if mask_path.is_file():
            mk = cv2.imread(str(mask_path), cv2.IMREAD_GRAYSCALE)
            if mk is None or mk.shape != t_alb.shape[:2]:
                raise InputError(f"{mask_path}: expected a {t_alb.shape[1]}x{t_alb.shape[0]} "
                                 f"grey image")
            mask = mk > 0
        else:
            mask = np.isfinite(t_alb).all(2) & (t_alb.max(2) > 0)
        result["texture"] = evaluate_texture(p_alb, t_alb, mask)
    return result


# ------------------------------------------------------------------------------ §4.1 alignment runs
def evaluate_run(run_dir, truth_dir) -> dict:
    """Per view rotation error (geodesic, degrees), camera-centre error (``position_error_mm``,
    head frame) and translation error (``translation_error_mm`` = |t_est − t_true|, the head
    origin in the camera frame) of
    ``run_dir/poses/<view>.json`` against ``truth_dir/views.json``, and per-class segmentation
    IoU of ``run_dir/segmentation/<view>_photo.png`` against ``truth_to_seg(labels_<view>.png)``
    when both and :mod:`mitsuface.segment_face` exist (the truth labels resized to the photo's
    size, nearest neighbour, for the views the run aligned from a downscaled copy, ``align
    --max-size``: ``RUN/capture/cameras.json`` ``"downscaled"``; any other size mismatch is an
    InputError).
    Medians over views under ``"median"``.

    With the run's fitted head and a truth mesh of the same topology the same three errors are
    also given ``*_head_aligned``: the estimated camera moved into the truth head frame by
    :func:`head_gauge` (the rigid map of fitted onto truth face, from geometry alone), i.e. the
    camera relative to the head it was fitted with; ``head_gauge`` reports that map. The same
    with that map refined to the scan-to-mesh frame (:func:`mesh_gauge` ``"scan"``) under
    ``*_scan_aligned``, and under ``"common_rotation"`` (:func:`common_rotation`, both frames)
    how much of the rotation errors is one turn shared by all views. The head is ``RUN/head.ply``
    where the run has one (:func:`head_gauge`); the errors relative to the identity-fitted head
    are then also given under ``"identity_head"``.

    A run whose cameras ``mitsuface align`` bundle-adjusted (``RUN/poses_landmarks/``) also gets
    the errors of the landmark poses before the bundle under ``"before_bundle"``, and one whose
    profiles joined the bundle (``RUN/poses_three_view/``) those of the front/±45° bundle before
    they did under ``"three_view_bundle"``, and one whose head fit re-bundled the cameras
    (``RUN/poses_bundle/``, :mod:`mitsuface.structure_fit`) those of the first bundle under
    ``"first_bundle"``, and one whose prior-placed profiles were placed again from the bundled
    front (``RUN/poses_prior/``, :data:`mitsuface.pipeline.PROFILE_REPLACE`) their align-stage
    poses under ``"align_stage_profiles"`` (all relative to the same head).

    A ``mitsuface refine`` run (``RUN/align/poses`` and a finished ``refine_k`` in
    ``RUN/stages.json``) is evaluated through its ``align`` folder, and its final cameras are added
    under ``"refined"`` (:func:`evaluate_refined_cameras`).
    """
    import cv2
    from mitsuface.camera import Camera
    run_dir, truth_dir = Path(run_dir), Path(truth_dir)
    vj = truth_dir / "views.json"
    if not vj.is_file():
        raise InputError(f"{vj}: required truth file is missing")
    if not (run_dir / "poses").is_dir() and (run_dir / "align" / "poses").is_dir() \
            and last_refined(run_dir) is not None:
        res = evaluate_run(run_dir / "align", truth_dir)
        res["refined"] = evaluate_refined_cameras(run_dir, truth_dir)
        return res
    if not (run_dir / "poses").is_dir():
        raise InputError(f"{run_dir}: not an alignment run (no poses/)")
    truth = json.loads(vj.read_text())
    try:
        from mitsuface import segment_face as seg
    except ImportError:  # TODO: drop once mitsuface.segment_face has landed
        seg = None
    regions = json.loads((truth_dir / "labels.json").read_text()) if (truth_dir / "labels.json").is_file() else None
    gauge = head_gauge(run_dir, truth_dir)
    shrunk = {}  # views the run aligned from a downscaled copy (align --max-size): name → factor
    if (run_dir / "capture" / "cameras.json").is_file():
        try:
            shrunk = json.loads((run_dir / "capture" / "cameras.json").read_text()).get(
                "downscaled", {}).get("factors", {})
        except ValueError:
            shrunk = {}
    out, pairs = {}, {}
    for pf in sorted((run_dir / "poses").glob("*.json")):
        view = pf.stem
        if view.endswith(".info") or view not in truth:
            continue
        est, tc = Camera.from_json(pf.read_text()), Camera.from_json(truth[view]["camera"])
        pairs[view] = (est, tc)
        rec = pose_record(est, tc, gauge)
        rec["head_yaw_truth_deg"] = round(float(truth[view]["head_yaw_deg"]), 3)
        if gauge is not None:
            g = gauge_camera(est, gauge["R"], gauge["t"])
            rec["translation_error_xyz_mm_head_aligned"] = [round(float(x), 3) for x in (g.t - tc.t) * 1e3]
        sp, tl = run_dir / "segmentation" / f"{view}_photo.png", truth_dir / f"labels_{view}.png"
        if seg is not None and regions is not None and sp.is_file() and tl.is_file():
            names = [regions[str(i)] for i in range(len(regions) - 1)]
            pred = cv2.imread(str(sp), cv2.IMREAD_UNCHANGED)
            ref = seg.truth_to_seg(cv2.imread(str(tl), cv2.IMREAD_UNCHANGED), names)
            if pred is not None and pred.ndim == 2 and pred.shape != ref.shape and view in shrunk:
                # this view's photo was aligned downscaled (align --max-size): the truth labels at that size
                ref = cv2.resize(ref, pred.shape[::-1], interpolation=cv2.INTER_NEAREST)
            if pred is None or pred.shape != ref.shape:
                raise InputError(f"{sp}: segmentation {None if pred is None else pred.shape} does "
                                 f"not match the truth label map {tl} {ref.shape} (another capture?)")
            iou = {}
            for k, name in enumerate(seg.SEG_CLASSES):
                a, b = pred == k, ref == k
                if (a | b).any():
                    iou[name] = round(float((a & b).sum() / (a | b).sum()), 4)
            rec["segmentation_iou"] = iou
        out[view] = rec
    if not out:
        raise InputError(f"{run_dir}: no pose of a truth view")
    keys = ["rotation_error_deg", "position_error_mm", "translation_error_mm"]
    if gauge is not None:
        keys += [k + "_head_aligned" for k in keys] + (
            [k + "_scan_aligned" for k in keys] if "scan" in gauge else [])
    med = {k: float(np.median([r[k] for r in out.values()])) for k in keys}
    res = {"views": out, "median": med}
    if gauge is not None and gauge.get("head") == "head.ply":
        # the same cameras relative to the identity-fitted head the alignment started from
        gi = head_gauge(run_dir, truth_dir, head="identity")
        if gi is not None:
            iv = {v: pose_record(est, tc, gi) for v, (est, tc) in pairs.items()}
            res["identity_head"] = {"views": iv, "median": {
                k: float(np.median([r[k] for r in iv.values()])) for k in keys}}
    # the landmark poses the bundle adjustment of mitsuface align started from, and its
    # front/±45° bundle before the profiles joined (pipeline.bundle_aligned), and the first
    # bundle before the head fit's second pass re-bundled it (structure_fit), and the profiles'
    # align-stage poses before they were placed again from the bundled front
    for folder, key in (("poses_landmarks", "before_bundle"), ("poses_three_view", "three_view_bundle"),
                        ("poses_bundle", "first_bundle"), ("poses_prior", "align_stage_profiles")):
        if (run_dir / folder).is_dir():
            before = {pf.stem: pose_record(Camera.from_json(pf.read_text()),
                                           Camera.from_json(truth[pf.stem]["camera"]), gauge)
                      for pf in sorted((run_dir / folder).glob("*.json")) if pf.stem in truth}
            if before:
                res[key] = {"views": before, "median": {
                    k: float(np.median([r[k] for r in before.values()])) for k in keys}}
    if gauge is not None:
        res["head_gauge"] = _gauge_summary(gauge)
        res["common_rotation"] = _common_rotations(pairs, gauge)
    return res


def _gauge_summary(gauge) -> dict:
    out = {k: gauge[k] for k in ("rotation_deg", "translation_mm", "n_vertices", "head") if k in gauge}
    if "scan" in gauge:
        out["scan"] = {k: gauge["scan"][k] for k in ("rotation_deg", "translation_mm", "from_umeyama_deg")}
    return out


def _common_rotations(pairs, gauge) -> dict:
    """:func:`common_rotation` in the head-aligned and (where given) the scan-aligned frame."""
    out = {"head_aligned": common_rotation(pairs, gauge)}
    if "scan" in gauge:
        out["scan_aligned"] = common_rotation(pairs, gauge["scan"])
    return out


def pose_errors(est, truth) -> tuple:
    """Camera pose error of ``est`` against ``truth`` (both in the same head frame): rotation
    (geodesic, deg), position = camera-centre distance (mm, ≈ rotation error × distance) and
    translation = |t_est − t_true| (mm, the head origin in the camera frame: the usual pose
    error). Returns ``(deg, position_mm, translation_mm)``."""
    from mitsuface.align_rigid import pose_change
    deg, mm = pose_change(est, truth)
    return deg, mm, float(np.linalg.norm(est.t - truth.t) * 1e3)


def pose_record(est, truth, gauge=None) -> dict:
    """{rotation_error_deg, position_error_mm, translation_error_mm} of camera ``est`` against
    ``truth`` (:func:`pose_errors`, rounded) and, with a ``gauge`` ({"R", "t"}: :func:`head_gauge`
    or :func:`mesh_gauge`), the same three ``*_head_aligned`` of ``est`` moved by it
    (:func:`gauge_camera`), and where the gauge has ``"scan"`` (the scan-to-mesh frame) the
    same three ``*_scan_aligned``."""
    d_deg, d_mm, t_mm = pose_errors(est, truth)
    rec = {"rotation_error_deg": round(d_deg, 4), "position_error_mm": round(d_mm, 3),
           "translation_error_mm": round(t_mm, 3)}
    if gauge is not None:
        ga_deg, ga_mm, ga_t_mm = pose_errors(gauge_camera(est, gauge["R"], gauge["t"]), truth)
        rec.update({"rotation_error_deg_head_aligned": round(ga_deg, 4),
                    "position_error_mm_head_aligned": round(ga_mm, 3),
                    "translation_error_mm_head_aligned": round(ga_t_mm, 3)})
        if "scan" in gauge:
            sc = gauge["scan"]
            sa_deg, sa_mm, sa_t_mm = pose_errors(gauge_camera(est, sc["R"], sc["t"]), truth)
            rec.update({"rotation_error_deg_scan_aligned": round(sa_deg, 4),
                        "position_error_mm_scan_aligned": round(sa_mm, 3),
                        "translation_error_mm_scan_aligned": round(sa_t_mm, 3)})
    return rec


def gauge_camera(camera, R, t):
    """``camera`` (head frame of the fitted head) expressed in the truth head frame, given the
    rigid map X_truth ≈ R X_fit + t: x = R_c X_fit + t_c = (R_c Rᵀ) X_truth + (t_c − R_c Rᵀ t)."""
    from mitsuface.camera import Camera
    R2 = camera.R @ np.asarray(R).T
    return Camera(camera.K, camera.width, camera.height, R2, camera.t - R2 @ np.asarray(t))


def head_gauge(run_dir, truth_dir, radius: float = CROP_RADIUS, head: str = "auto") -> dict | None:
    """Rigid map (no scale) from the run's head to the truth head, over the face crop.

    A camera pose is only defined relative to a head; the run's head and the truth head are
    different shapes whose frames need not coincide (the template's origin sits at its own
    neck/skull, not the subject's). With the same topology (synthetic subjects of the same
    template) the least-squares rigid transform (Umeyama, no scale) of the head's face-crop
    vertices (truth vertices within ``radius`` m of the truth nose tip, the most +z vertex) onto
    the truth ones fixes that gauge once per capture, from the geometry alone (no camera enters
    it). The run's head: ``RUN/head.ply`` (the identity-fitted head moved onto the bundle's
    structure, :mod:`mitsuface.structure_fit`) where the run has one and ``head`` is "auto",
    else (or with ``head`` = "identity") the template + identity weights of ``RUN/identity.json``.
    Returns ``{"R": (3, 3), "t": (3,) m, "rotation_deg", "translation_mm", "n_vertices", "scan",
    "head"}`` (``"scan"``: the scan-to-mesh frame, :func:`mesh_gauge`; ``"head"``: "head.ply" or
    "identity") or None (no identity.json / truth mesh, or another topology).
    """
    run_dir, truth_dir = Path(run_dir), Path(truth_dir)
    mesh_file = truth_dir / "mesh.ply"
    summ = run_dir / "summary.json"
    if not (run_dir / "identity.json").is_file() or not mesh_file.is_file():
        return None
    try:
        name = json.loads(summ.read_text()).get("template", "makehuman") if summ.is_file() else "makehuman"
        from mitsuface.project_photons import fitted_head
        from mitsuface.template import load_template
        head_mesh = fitted_head(run_dir, load_template(name))
        used = "identity"
        if head == "auto" and (run_dir / "head.ply").is_file():
            m = load_mesh_file(run_dir / "head.ply")
            if m.vertices.shape == head_mesh.vertices.shape:
                head_mesh, used = m, "head.ply"
        fit = np.asarray(head_mesh.vertices, np.float64)
    except (OSError, ValueError, KeyError):
        return None
    g = mesh_gauge(fit, load_mesh_file(mesh_file).vertices, radius, faces=head_mesh.faces)
    if g is not None:
        g["head"] = used
    return g


def mesh_gauge(vertices, truth_vertices, radius: float = CROP_RADIUS, faces=None) -> dict | None:
    """Rigid map X_truth ≈ R X + t (Umeyama, no scale) of a head ``vertices`` (V, 3) m onto the
    truth head ``truth_vertices`` (V, 3) m of the same topology, over the truth face crop
    (vertices within ``radius`` m of the most +z truth vertex). Returns ``{"R", "t" (m),
    "rotation_deg", "translation_mm", "n_vertices"}``, or None for another topology.

    With the head's ``faces`` (F, 3) also ``"scan"``: the same map refined as the geometry
    protocol aligns a mesh to the truth (:func:`geometry_errors`: point-to-plane :func:`icp` of
    the truth face-crop points onto the head's surface, started here from the Umeyama map), i.e.
    the frame in which the scan-to-mesh error is measured. The two differ where the head's
    vertices have slid along its surface relative to the truth's (a refined mesh: L_edge and
    L_laplace hold its shape, not which surface point each vertex sits on), which biases the
    vertex-to-vertex map but not the surface-to-surface one. ``"scan"`` has ``"R"``, ``"t"``,
    ``"rotation_deg"`` / ``"translation_mm"`` (its own size) and ``"from_umeyama_deg"``."""
    from mitsuface.align_rigid import rotation_angle_deg
    fit = np.asarray(vertices, np.float64)
    vt = np.asarray(truth_vertices, np.float64)
    if vt.shape != fit.shape:
        return None
    crop = face_crop(vt, vt[np.argmax(vt[:, 2])], radius)
    R, t = align_rigid_landmarks(fit[crop], vt[crop])
    out = {"R": R, "t": t, "rotation_deg": round(rotation_angle_deg(R, np.eye(3)), 4),
           "translation_mm": round(float(np.linalg.norm(t) * 1e3), 3), "n_vertices": int(crop.sum())}
    if faces is not None:
        Rs, ts = icp(fit, np.asarray(faces), vt[crop], R, t)
        out["scan"] = {"R": Rs, "t": ts, "rotation_deg": round(rotation_angle_deg(Rs, np.eye(3)), 4),
                       "translation_mm": round(float(np.linalg.norm(ts) * 1e3), 3),
                       "from_umeyama_deg": round(rotation_angle_deg(Rs, R), 4)}
    return out


def common_rotation(pairs, gauge) -> dict | None:
    """How much of the cameras' rotation error one rotation of the head explains.

    pairs: view → (estimated camera in the head's frame, truth camera); gauge: {"R", "t"}
    (:func:`mesh_gauge` or its ``"scan"``). Each view's error is the axis-angle vector ω_v of
    R_trueᵀ R_est (the head frame's rotation that camera sees, degrees); their mean ω̄ is the
    part all views share (the head turned by ω̄ relative to the truth, as the cameras see it),
    ``residual_deg`` |ω_v − ω̄| what is left per view (the cameras' disagreement with one
    another). Returns ``{"common_deg": |ω̄|, "common_axis_deg": ω̄ (3,), "residual_deg": {view: deg}}``
    or None without views."""
    from scipy.spatial.transform import Rotation
    if gauge is None or not pairs:
        return None
    w = {v: Rotation.from_matrix(tc.R.T @ gauge_camera(est, gauge["R"], gauge["t"]).R).as_rotvec(degrees=True)
         for v, (est, tc) in pairs.items()}
    mean = np.mean(list(w.values()), axis=0)
    return {"common_deg": round(float(np.linalg.norm(mean)), 4),
            "common_axis_deg": [round(float(x), 4) for x in mean],
            "residual_deg": {v: round(float(np.linalg.norm(x - mean)), 4) for v, x in w.items()}}


def last_refined(run_dir) -> tuple | None:
    """``(k, RUN/refine_k)`` of a ``mitsuface refine`` run's last finished refinement stage (from
    ``stages.json``), or None (not a refine run, or no refinement finished yet)."""
    run_dir = Path(run_dir)
    try:
        finished = json.loads((run_dir / "stages.json").read_text())["finished"]
    except (OSError, ValueError, KeyError, TypeError):
        return None
    ks = [int(s.split("_")[1]) for s in finished if re.fullmatch(r"refine_\d+", s)]
    return (max(ks), run_dir / f"refine_{max(ks)}") if ks else None


def evaluate_refined_cameras(run_dir, truth_dir) -> dict:
    """Pose errors of a refine run's final cameras ``RUN/refine_k/cameras/<view>.json`` (k the
    last finished refinement; §4.4: the cameras that outer iteration refined the geometry with —
    re-solved by the bundle adjustment, and moved jointly when ``camera_lr`` > 0) against
    ``truth_dir/views.json``, raw and relative to the head they were refined with
    (``*_head_aligned``: moved into the truth frame by :func:`mesh_gauge` of ``refine_k/mesh.ply``
    onto the truth mesh; same topology only; ``*_scan_aligned``: by its ``"scan"`` refinement,
    the frame the scan-to-mesh error of that mesh is measured in). Same keys as
    :func:`evaluate_run`'s views, plus ``"outer": k``, ``"head_gauge"`` and ``"common_rotation"``
    (:func:`common_rotation`: the part of the rotation errors one turn of the head explains).
    InputError when the run has no finished refinement."""
    from mitsuface.camera import Camera
    run_dir, truth_dir = Path(run_dir), Path(truth_dir)
    last = last_refined(run_dir)
    if last is None:
        raise InputError(f"{run_dir}: no finished refine_k stage in stages.json")
    k, folder = last
    if not (truth_dir / "views.json").is_file():
        raise InputError(f"{truth_dir / 'views.json'}: required truth file is missing")
    truth = json.loads((truth_dir / "views.json").read_text())
    gauge = None
    if (folder / "mesh.ply").is_file() and (truth_dir / "mesh.ply").is_file():
        head = load_mesh_file(folder / "mesh.ply")
        gauge = mesh_gauge(head.vertices, load_mesh_file(truth_dir / "mesh.ply").vertices, faces=head.faces)
    out, pairs = {}, {}
    for pf in sorted((folder / "cameras").glob("*.json")):
        if pf.stem not in truth:
            continue
        est, tc = Camera.from_json(pf.read_text()), Camera.from_json(truth[pf.stem]["camera"])
        pairs[pf.stem] = (est, tc)
        out[pf.stem] = pose_record(est, tc, gauge)
    if not out:
        raise InputError(f"{folder / 'cameras'}: no camera of a truth view")
    med = {key: float(np.median([r[key] for r in out.values()])) for key in next(iter(out.values()))}
    res = {"outer": k, "views": out, "median": med}
    if gauge is not None:
        res["head_gauge"] = _gauge_summary(gauge)
        res["common_rotation"] = _common_rotations(pairs, gauge)
    return res
