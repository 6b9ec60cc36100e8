"""Metric scale from the phone's dual camera (paper §3: stereo depth per view).

Photos alone cannot tell a head's size: scaling the head and every camera position by the same
factor s about the head origin leaves every image unchanged (x = K (R X + t) is invariant under
X → sX, t → st). The landmark/silhouette fit of the template (:mod:`mitsuface.align_rigid`)
therefore inherits the size of the template's identity prior, and its cameras sit too near or too
far by the same factor: on the synthetic benchmark subjects the fitted face is 0.97–1.02 × the
true one (seed 22, 2 % too large: face-crop median 0.59 mm rigidly aligned, 0.37 mm with a
similarity; 1 % of a 0.6 m camera distance is 6 mm).

A dual camera fixes it: the second image of each view is taken by a camera shifted by the known
baseline B along the main camera's +x axis, same intrinsics and orientation (a rectified pair;
``capture/cameras.json`` ``"stereo": {"baseline_m": B}``, images ``<view>_stereo.jpg``). A
surface point at depth z (main camera frame, metres) appears in the second image shifted left by
the disparity d = f_x B / z px. With the aligned head and camera the depth map z(x) of every
face pixel is known up to the unknown factor s (true depth = s z(x)), so

    C(s) = mean_x∈M | L₁(x) − L₂(u − f_x B / (s z(x)), v) |

(L the local-contrast images of :func:`mitsuface.cross_view.local_contrast`, M the face pixels
seen by both segmentations, eroded away from the silhouette) is smallest at the true s. The
scale is a 1-D search per view (coarse grid, then a fine grid and a parabola), the median over
the views, not a per-pixel stereo match: it averages over every face pixel of a view.

Measured (``benchmarks/metric_scale.py``, ``benchmarks/results/metric_scale.json``): see README.
"""
from __future__ import annotations

import json
from dataclasses import dataclass

import numpy as np

#: Search range of s (true size / fitted size) and the grids: coarse step, then fine step over
#: ± two coarse steps around the coarse minimum.
SCALE_RANGE = (0.85, 1.15)
COARSE_STEP, FINE_STEP = 0.01, 0.001
#: Local-contrast σ (px at 512 px; scaled with the image width) and the erosion (px) of the
#: face mask away from the silhouette (where z(x) of a slightly wrong pose is the background's).
CONTRAST_SIGMA_PX, ERODE_PX = 3.0, 7
#: A view whose cost curve varies by less than this fraction of its minimum carries no scale
#: information (e.g. a failed alignment); it is left out of the joint cost.
MIN_CONTRAST = 0.02


@dataclass
class StereoView:
    """One view's input to :func:`estimate_stereo_scale`.

    photo, photo2: (H, W, 3) float32 [0, 1] the main and the second (stereo) image;
    depth: (H, W) float64 z of the aligned head in the main camera frame (metres), NaN off it;
    mask: (H, W) bool the pixels to compare (face, away from the silhouette);
    fx: focal length (px) of both cameras; baseline_m: B (metres, second camera at +B along x);
    centroid_m: (3,) mean of the compared surface points in the main camera frame (metres), or
    None (only :func:`view_cameras` uses it).
    """

    photo: np.ndarray
    photo2: np.ndarray
    depth: np.ndarray
    mask: np.ndarray
    fx: float
    baseline_m: float
    centroid_m: np.ndarray | None = None


#: Fewest compared pixels (mask ∩ finite positive depth) a view needs for a cost curve.
MIN_PIXELS = 50


def usable_mask(view: StereoView) -> np.ndarray:
    """(H, W) bool: the pixels :func:`stereo_cost` compares (mask and a finite depth > 0)."""
    return np.asarray(view.mask, bool) & np.isfinite(view.depth) & (np.nan_to_num(view.depth) > 0)


def stereo_cost(view: StereoView, scales) -> np.ndarray:
    """C(s) of the module docstring for each ``scales`` (S,) → (S,) float64 (mean |ΔL|).
    ValueError when fewer than :data:`MIN_PIXELS` pixels are usable (:func:`usable_mask`)."""
    import cv2
    from mitsuface.cross_view import local_contrast
    m = usable_mask(view)
    if m.sum() < MIN_PIXELS:
        raise ValueError(f"stereo_cost(): only {int(m.sum())} usable pixels")
    h, w = m.shape
    sigma = CONTRAST_SIGMA_PX * w / 512.0
    L1 = local_contrast(view.photo, m, sigma)
    uu, vv = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    z = np.where(m, view.depth, 1.0)
    img2 = np.asarray(view.photo2, np.float32)
    out = []
    for s in np.asarray(scales, np.float64):
        d = (view.fx * view.baseline_m / (s * z)).astype(np.float32)
        warped = cv2.remap(img2, uu - d, vv, cv2.INTER_CUBIC, borderMode=cv2.BORDER_REPLICATE)
        L2 = local_contrast(warped, m, sigma)
        out.append(float(np.mean(np.abs(L1[m] - L2[m]))))
    return np.asarray(out)


def _parabola_min(x: np.ndarray, c: np.ndarray) -> float:
    i = int(np.argmin(c))
    if 0 < i < len(c) - 1:
        a, b, e = c[i - 1], c[i], c[i + 1]
        den = a - 2 * b + e
        if den > 0:
            return float(x[i] + 0.5 * (a - e) / den * (x[1] - x[0]))
    return float(x[i])


def estimate_stereo_scale(views, scale_range=SCALE_RANGE, scale_from=None) -> tuple[float | None, dict]:
    """Scale s (true / fitted) of one capture from its views, :class:`StereoView` each.

    Per view the minimiser s_k of C(s) (coarse grid over ``scale_range``, fine grid around the
    coarse minimum, parabola); a view counts when its curve has a minimum (contrast
    ``(max − min) / min`` ≥ :data:`MIN_CONTRAST`) inside the range. s = the median of the s_k:
    each s_k also carries that view's own camera-distance error (the fitted head's shape, not
    its size, sets how far the silhouette fit put each camera: on seed 1 the front camera 2 %
    too far, the 45° ones 0.5 % too near, and s_k follows), which the median of the views
    averages out as far as it can. ``scale_from`` (indices, default all) limits which counted
    views enter that median (the others still get their s_k, for :func:`view_cameras`).
    A view with fewer than :data:`MIN_PIXELS` usable pixels (its aligned head misses the
    photo's face: a failed pose) gets only ``skipped`` (the reason) and does not count.
    Returns ``(s, info)``; s is None when no view of ``scale_from`` counts (info["reason"]).
    info: per view (in order) ``s_view`` and ``contrast``, the views counted (``used``), those
    in the median (``scale_used``) and ``spread`` (max − min of their s_k).
    """
    views = list(views)
    lo, hi = scale_range
    coarse = np.arange(lo, hi + 1e-9, COARSE_STEP)
    per, used = [], []
    for k, v in enumerate(views):
        n_px = int(usable_mask(v).sum())
        if n_px < MIN_PIXELS:       # the aligned head misses the photo's face (a failed pose)
            per.append({"skipped": f"only {n_px} usable pixels (the aligned head does not "
                                   f"cover the photo's face)"})
            continue
        c = stereo_cost(v, coarse)
        contrast = float((c.max() - c.min()) / max(c.min(), 1e-3))   # ~0 costs: no texture
        i = int(np.argmin(c))
        rec = {"s_view_coarse": round(float(coarse[i]), 4), "contrast": round(contrast, 4)}
        if contrast >= MIN_CONTRAST and 0 < i < len(coarse) - 1:
            fine = np.arange(coarse[i] - 2 * COARSE_STEP, coarse[i] + 2 * COARSE_STEP + 1e-9,
                             FINE_STEP)
            rec["s_view"] = round(_parabola_min(fine, stereo_cost(v, fine)), 5)
            used.append(k)
        if v.centroid_m is not None:
            rec["centroid_m"] = [round(float(x), 6) for x in v.centroid_m]
        per.append(rec)
    pick = [k for k in used if scale_from is None or k in set(scale_from)]
    info = {"views": per, "used": used, "scale_used": pick, "range": [lo, hi]}
    if not pick:
        which = "view's" if scale_from is None else "scale view's"
        return None, {**info, "reason": f"no {which} cost curve has a minimum inside the range "
                                        f"{lo}–{hi} (contrast ≥ {MIN_CONTRAST})"}
    sk = np.array([per[k]["s_view"] for k in pick])
    info["spread"] = round(float(sk.max() - sk.min()), 5)
    return float(np.median(sk)), info


def stereo_view(photo_rgb8, photo2_rgb8, mesh, camera, face_mask, baseline_m: float,
                erode_px: int = ERODE_PX) -> StereoView:
    """:class:`StereoView` of an aligned view: depth of ``mesh`` (:class:`~mitsuface.types.Mesh`,
    metres) from ``camera`` (:class:`~mitsuface.camera.Camera`), compared where the mesh and
    ``face_mask`` (H, W) bool (e.g. the photo's segmentation > 0) both hold, eroded ``erode_px``."""
    import cv2
    from mitsuface.render import raycast
    p1 = np.asarray(photo_rgb8)
    p2 = np.asarray(photo2_rgb8)
    if p1.shape != p2.shape:
        raise ValueError(f"stereo_view(): main {p1.shape} and second image {p2.shape} differ")
    if p1.shape[:2] != (camera.height, camera.width):
        raise ValueError(f"stereo_view(): image {p1.shape[:2]} vs camera "
                         f"({camera.height}, {camera.width})")
    rc = raycast(mesh, camera)
    hit = rc["mask"]
    z = np.full(hit.shape, np.nan)
    z[hit] = camera.to_camera(rc["position"][hit].astype(np.float64))[:, 2]
    m = hit & np.asarray(face_mask, bool)
    k = 2 * int(erode_px) + 1
    m = cv2.erode(m.astype(np.uint8), np.ones((k, k), np.uint8)).astype(bool)
    centroid = camera.to_camera(rc["position"][m].astype(np.float64)).mean(0) if m.any() else None
    return StereoView(p1.astype(np.float32) / 255.0, p2.astype(np.float32) / 255.0, z, m,
                      float(camera.fx), float(baseline_m), centroid)


def view_cameras(rec: dict) -> dict:
    """The metric camera of every view from a ``metric_scale.json`` record (``scale`` s,
    ``stereo_views``, the per-view ``views`` and ``used`` of :func:`estimate_stereo_scale`,
    ``unscaled_poses``) → {view: :class:`~mitsuface.camera.Camera`}.

    The head gets the capture's size s, so every camera first goes to t → s t
    (:func:`scaled_camera`). A view whose own cost curve counted also says how deep its face
    really is: s_k times its fitted depth. That view's camera is then moved along the ray
    through the compared face points' centroid c̄ (its camera frame, unscaled) until that
    centroid sits at depth s_k c̄_z: t → s t + (s_k − s) c̄. This corrects the view's own
    distance error of the silhouette fit (:func:`estimate_stereo_scale`), which one s for all
    views cannot, and leaves the centroid's pixel where it was. (Scaling that view's t by s_k
    instead overshoots: the face lies ~0.1 m nearer than the head origin.) Views without a
    counted curve (profiles placed from a prior, pairs without texture) keep s t.
    """
    from mitsuface.camera import Camera
    s = float(rec["scale"])
    out = {v: scaled_camera(Camera.from_json(json.dumps(c)), s)
           for v, c in rec["unscaled_poses"].items()}
    names = rec.get("stereo_views", [])
    for i in rec.get("used", []):
        per = rec["views"][i]
        v = names[i]
        if v in out and per.get("s_view") is not None and per.get("centroid_m") is not None:
            cam = out[v]
            t = cam.t + (float(per["s_view"]) - s) * np.asarray(per["centroid_m"], np.float64)
            out[v] = Camera(cam.K, cam.width, cam.height, cam.R, t)
    return out


def scaled_camera(camera, s: float):
    """The camera of the same image after the head is scaled by ``s`` about its origin
    (t → s t; K, R unchanged)."""
    from mitsuface.camera import Camera
    return Camera(camera.K, camera.width, camera.height, camera.R, float(s) * camera.t)
