"""Cross-view texture parallax: L_xview, an extension of the multi-view objective (§4.3–4.4).

Each view's surrogate texture T^k reproduces its own photo, so L_photo and L_sem^k only say where
view k's *segmentation boundaries* are; inside a region (a cheek, the forehead) nothing ties the
views together, and a shape error there is invisible. The colours do tie them: project photo j
(unwarped) onto the current mesh v^k from camera j, giving the texture T'_j; seen from camera k
that texture shows each skin feature (freckle, mole, pore pattern) where v^k puts the surface
point that camera j saw it on. If v^k is off that surface along j's ray by δ, the feature appears
displaced from where photo k shows it by the parallax ≈ δ · sin(angle between the views).

For an ordered pair (j → k) of neighbouring views:

1. T'_j = photo j projected onto v^k (:func:`mitsuface.project_photons.project_photons`);
2. render v^k with T'_j from camera k (ambient: the colours as projected);
3. optical flow g from that render to photo k on local-contrast-normalised grey images
   (:func:`local_contrast`: the two differ by the light, which turns with the head, not by the
   fine texture), OpenCV DIS, kept where the forward and backward flows agree;
4. sample points x⁰_i (surface points at pixel centres p_i of view k, seen by both cameras, not
   grazing): the skin feature there is at X*_i, the closest point of camera j's ray through x⁰_i
   and camera k's ray through p_i + g(p_i) (triangulation);
5. the surface should pass through X*_i: point-to-plane residual r_i = n_i · (x_i(v) − X*_i)
   with n_i the start normal (the surface may slide along itself: which surface point carries
   the feature is the texture's business, not the geometry's).

L_xview = Σ_pairs 1/J Σ_i (s_i r_i)², s_i = f_k / z_i (px per metre at the sample's depth in
view k), so it is in px² like L_sem (:func:`mitsuface.refine_geometry.L_xview`). A first form that
instead asked Ψ̃_k(x_i) → p_i + g and Ψ̃_j(x_i) → Ψ̃_j(x⁰_i) of the *surface point* x_i
(:data:`XVIEW_FORM` "two_view_reprojection") fights every other pair over the tangential motion
(a translated test plane only got half-way). Measured on seed 21 at 512 px
(truth cameras, the landmark-fitted start): the parallax the start's shape error predicts has a
median of 2.3–4.2 px per pair and the flow g recovers it to a median end-point error of
0.6–1.3 px; the triangulated depth change correlates 0.948 with the true one
(benchmarks/cross_view_figure.py), but only 0.22 after one refinement (the flow's floor, ≈ 0.2–0.3
mm). That floor is the 512-px flow's: with the terms' flow on the 1024-px photos
(``[run] xview_size``, :func:`mitsuface.refine_run.rescale_pairs`; the bundle's too,
``xview_bundle_size``) development seeds 22 / 23 went 0.326 / 0.228 → 0.187 / 0.190 mm (README).
In the SEM_LARGESTEPS preset at 512 px (README, refine.json / refine_xview5.json): with truth
cameras and segmentations 0.329 → 0.2175 mm after one outer iteration (−34 %; −16 % without it),
later outer iterations worse again; in the pipeline, one outer iteration, seeds 21–25: median
change +2.5 % (+25 % without it). Not in the paper (which keeps the views apart through their
textures only).

Units: pixels (OpenCV convention) at the refinement size; metres for positions.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mitsuface.camera import Camera
from mitsuface.types import Mesh

#: Neighbour views whose photos are projected and seen from each view (j → k for k in PAIRS[j]).
PAIRS = {"front": ("left45", "right45"), "left45": ("front", "left90"),
         "right45": ("front", "right90"), "left90": ("left45",), "right90": ("right45",)}
#: Gaussian σ (px at 512) of the local mean / contrast of :func:`local_contrast`.
CONTRAST_SIGMA_PX = 3.0
#: Masks of the local contrast in :func:`pair_terms`: "own" (the render's hit mask and photo k's
#: face segmentation) or "both" (their intersection, for both images: the edge of a mask is a
#: strong feature of its contrast image, and where the render's silhouette and photo k's
#: segmentation disagree the flow matches those edges instead of the skin). Session 28: "both"
#: took seed 107's one-round bundle drift from the truth cameras from 0.51° to 0.11°, but the
#: refinement with it was lower on 2 of 4 seeds and the alignment's head worse (README "The
#: cross-view flow's shrinkage and its mask edges"), so "own" stays the default.
CONTRAST_MASKS = ("own", "both")
#: Forward–backward disagreement (px) above which a flow vector is dropped.
FB_MAX_PX = 1.0
#: Sample points need −n·r ≥ this in both views (grazing surface: least reliable parallax).
MIN_COS = 0.35
#: A sample point is "seen by camera j" if j's ray through its projection hits within this (m).
VISIBLE_TOL_M = 1e-3
#: Flow vectors longer than this (px at 512) are dropped as mismatches.
MAX_FLOW_PX = 12.0
#: Rays closer to parallel than this (degrees) do not triangulate: dropped.
MIN_RAY_ANGLE_DEG = 8.0
#: Which residual L_xview uses (recorded by the benchmarks): the point-to-plane one.
XVIEW_FORM = "point_plane"


@dataclass(frozen=True)
class XViewPair:
    """One pair's L_xview samples. samples: :class:`~mitsuface.refine_geometry.SemSamples` of v^k
    in view k (J points); target_k: (J, 2) px p_i + g(p_i) in view k; target_j: (J, 2) px
    Ψ̃_j(x⁰_i) in view j; points: (J, 3) m the triangulated X*_i; normals: (J, 3) unit start face
    normals n_i; px_per_m: (J,) s_i = f_k / z_i; info: dict of counts and flow statistics."""

    src: str
    dst: str
    samples: object
    target_k: np.ndarray
    target_j: np.ndarray
    points: np.ndarray
    normals: np.ndarray
    px_per_m: np.ndarray
    info: dict

    def term(self) -> tuple:
        """(samples, X*, n, s): the arguments of :func:`mitsuface.refine_geometry.L_xview`."""
        return (self.samples, self.points, self.normals, self.px_per_m)


def subset_pair(pr: XViewPair, keep: np.ndarray) -> XViewPair:
    """``pr`` with only the samples where ``keep`` (J,) bool is True (info unchanged)."""
    from mitsuface.refine_geometry import SemSamples
    keep = np.asarray(keep, bool)
    smp = SemSamples(pr.samples.face[keep], pr.samples.bary[keep], pr.samples.pixel[keep])
    return XViewPair(pr.src, pr.dst, smp, pr.target_k[keep], pr.target_j[keep],
                     pr.points[keep], pr.normals[keep], pr.px_per_m[keep], pr.info)


def triangulate(cam_j: Camera, uv_j: np.ndarray, cam_k: Camera, uv_k: np.ndarray) -> tuple:
    """Midpoints (N, 3) m of the closest points of camera j's rays through ``uv_j`` (N, 2) px and
    camera k's through ``uv_k``, and the angle between the rays (N,) degrees."""
    oj, dj = cam_j.pixel_rays(np.asarray(uv_j, np.float64))
    ok, dk = cam_k.pixel_rays(np.asarray(uv_k, np.float64))
    w = oj - ok
    a, b, c = (dj * dj).sum(1), (dj * dk).sum(1), (dk * dk).sum(1)
    d, e = (dj * w).sum(1), (dk * w).sum(1)
    den = np.maximum(a * c - b * b, 1e-12)
    s, t = (b * e - c * d) / den, (a * e - b * d) / den
    ang = np.degrees(np.arccos(np.clip(b / np.sqrt(a * c), -1.0, 1.0)))
    return 0.5 * ((oj + s[:, None] * dj) + (ok + t[:, None] * dk)), ang


def local_contrast(img: np.ndarray, mask: np.ndarray, sigma: float) -> np.ndarray:
    """(H, W) float32 grey ``(g − μ_σ) / (s_σ + ε)`` inside ``mask`` (0 outside): g the mean of the
    channels, μ_σ and s_σ the mask-normalised Gaussian local mean and standard deviation."""
    import cv2
    g = np.asarray(img, np.float32)
    g = g.mean(-1) if g.ndim == 3 else g
    m = np.asarray(mask, bool)
    g = np.where(m, g, 0).astype(np.float32)
    w = np.maximum(cv2.GaussianBlur(m.astype(np.float32), (0, 0), sigma), 1e-3)
    d = g - cv2.GaussianBlur(g, (0, 0), sigma) / w
    d = np.where(m, d, 0).astype(np.float32)
    s = np.sqrt(np.maximum(cv2.GaussianBlur(d * d, (0, 0), sigma) / w, 0))
    eps = 0.02 * float(np.median(g[m])) + 1e-4 if m.any() else 1.0
    return np.nan_to_num(np.where(m, d / (s + eps), 0)).astype(np.float32)


#: DIS settings of :func:`texture_flow`: "medium" = OpenCV's medium preset; "fine" = that preset
#: down to the finest scale, 8 px patches every 2 px, 50 gradient-descent and 10 variational
#: iterations. On seeds 21–22 (truth cameras, start mesh; README) "fine" triangulates the depth
#: change with median errors 0.197 / 0.182 / 0.262 / 0.242 mm against 0.209 / 0.182 / 0.283 /
#: 0.286 mm ("medium"), from fewer samples (its forward–backward check passes fewer); in the
#: refinement with aligned cameras it is no better (README), so "medium" stays the default.
#: "medium_warp" / "fine_warp" (session 28): those settings, then :data:`WARP_PASSES` times image
#: b warped back by the flow so far and DIS run again on the residual, composed (iterative
#: warping). DIS shrinks a spatially varying shift: on a 1024-px photo moved by a smooth 2-px
#: field varying over 15 / 40 px, the least-squares gain of the found flow on the true one is
#: 0.886 / 0.973 ("medium"), 0.957 / 0.996 ("medium_warp"), 0.976 / 0.994 ("fine"), 0.993 /
#: 0.999 ("fine_warp"; end-point error median at 15 px 0.37 / 0.22 / 0.11 / 0.08 px), at 0.34 /
#: 1.38 / 2.71 / 7.94 s per forward + backward pair with two other processes on the 2 cores
#: (``benchmarks/flow_shrinkage.py`` → ``benchmarks/results/flow_shrinkage_s28.json``). In the
#: pipeline "fine_warp" raised the alignment's head error on both seeds tried and lowered the
#: refinement's on 2 of 4 (README "The cross-view flow's shrinkage and its mask edges"), so
#: "medium" stays the default.
FLOW_SETTINGS = ("medium", "fine", "medium_warp", "fine_warp")
#: Residual passes of the "…_warp" settings.
WARP_PASSES = 2


def texture_flow(a: np.ndarray, b: np.ndarray, settings: str = "medium") -> tuple:
    """DIS optical flow (OpenCV; :data:`FLOW_SETTINGS`) from image ``a`` to ``b`` ((H, W) float32
    local contrast), with a forward–backward check. Returns ``(g (H, W, 2) float32 px,
    b(p + g(p)) ≈ a(p), ok (H, W) bool)``."""
    import cv2
    if settings not in FLOW_SETTINGS:
        raise ValueError(f"texture_flow(): settings {settings!r} not in {FLOW_SETTINGS}")
    to8 = lambda x: np.clip(x * 40.0 + 128.0, 0, 255).astype(np.uint8)  # noqa: E731
    A, B = to8(a), to8(b)
    dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM)
    if settings.startswith("fine"):
        dis.setFinestScale(0)
        dis.setPatchSize(8)
        dis.setPatchStride(2)
        dis.setGradientDescentIterations(50)
        dis.setVariationalRefinementIterations(10)
    h, w = a.shape
    xs, ys = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))

    def flow(y, X, Y):
        f = dis.calc(X, Y, None)
        for _ in range(WARP_PASSES if settings.endswith("_warp") else 0):
            # y warped back by f: y(p + f(p)) ≈ the first image at p; its residual r composes with f
            yw = to8(cv2.remap(y, xs + f[..., 0], ys + f[..., 1], cv2.INTER_LINEAR,
                               borderMode=cv2.BORDER_REPLICATE))
            r = dis.calc(X, yw, None)
            f = r + cv2.remap(f, xs + r[..., 0], ys + r[..., 1], cv2.INTER_LINEAR,
                              borderMode=cv2.BORDER_REPLICATE)
        return f

    fw = flow(b, A, B)
    bw = flow(a, B, A)
    back = cv2.remap(bw, xs + fw[..., 0], ys + fw[..., 1], cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_CONSTANT, borderValue=(1e3, 1e3))
    ok = np.linalg.norm(fw + back, axis=-1) <= FB_MAX_PX
    return fw, ok


def relight_ratio(mesh: Mesh, rc: dict, sh_from: np.ndarray, sh_to: np.ndarray) -> np.ndarray:
    """(H, W, 3) E_to(n) / E_from(n) at the hit pixels of ``rc`` (:func:`mitsuface.render.raycast`
    of ``mesh``; 1 elsewhere): n the interpolated vertex normal, E the diffuse irradiance of the
    head-frame SH coefficients ``sh_from`` / ``sh_to`` (9, 3) (no shadowing). Multiplying photo
    j's projected texture by it re-lights it from view j's lighting to view k's (the light stays in
    the world while the head turns), so only the albedo pattern is left for the flow to match.
    Measured in the refinement (``[run] xview_relight``, README): no better on the development
    seeds, so off by default."""
    from mitsuface.project_photons import _interp, _unit, _vertex_normals
    from mitsuface.sh import sh_irradiance
    hit = rc["mask"]
    out = np.ones(hit.shape + (3,), np.float64)
    if not hit.any():
        return out
    n = _unit(_interp(_vertex_normals(mesh), mesh, rc["face_id"][hit], rc["bary"][hit]))
    e_from, e_to = sh_irradiance(sh_from, n), sh_irradiance(sh_to, n)
    floor = 1e-3 * max(float(np.abs(e_from).max()), 1e-12)
    out[hit] = np.maximum(e_to, 0.0) / np.maximum(e_from, floor)
    return out


def pair_terms(mesh: Mesh, photo_j: np.ndarray, cam_j: Camera, photo_k: np.ndarray,
               cam_k: Camera, face_k: np.ndarray, texture_size: int, stride: int = 2,
               spp: int = 16, texture_j: np.ndarray | None = None,
               src: str = "j", dst: str = "k", relight=None, flow: str = "medium",
               contrast_mask: str = "own") -> XViewPair:
    """The L_xview samples and targets of the pair (j → k) on v^k = ``mesh`` (module docstring).

    photo_j, photo_k: (h, w, 3) float32 linear RGB at the cameras' size; cam_j, cam_k: the
    views' cameras (same frame as ``mesh``); face_k: (h, w) bool, not background in photo k's
    segmentation; texture_size: T of T'_j; stride: every stride-th pixel row and column is a
    sample; texture_j: T'_j if already projected (it only depends on photo j, v^k and cam_j);
    relight: None or (sh_j, sh_k) head-frame SH (9, 3) of the two views: the render of T'_j is
    re-lit from j's lighting to k's (:func:`relight_ratio`) before the flow; flow: the
    :func:`texture_flow` settings; contrast_mask: :data:`CONTRAST_MASKS`.
    """
    import cv2
    from mitsuface.project_photons import project_photons
    from mitsuface.refine_geometry import SemSamples, face_normals, facing_cosine
    from mitsuface.refine_run import render_view
    from mitsuface.render import raycast, raycast_pixels
    if texture_j is None:
        texture_j, _ = project_photons(photo_j, mesh, cam_j, texture_size)
    img = render_view(mesh, texture_j, cam_k, spp)
    rc = raycast(mesh, cam_k)
    if relight is not None:
        img = (img * relight_ratio(mesh, rc, relight[0], relight[1])).astype(np.float32)
    s = CONTRAST_SIGMA_PX * cam_k.width / 512.0
    ma = rc["mask"]
    mb = np.asarray(face_k, bool)
    if contrast_mask not in CONTRAST_MASKS:
        raise ValueError(f"pair_terms(): contrast_mask {contrast_mask!r} not in {CONTRAST_MASKS}")
    ma_c, mb_c = (ma & mb, ma & mb) if contrast_mask == "both" else (ma, mb)
    g, ok = texture_flow(local_contrast(img, ma_c, s), local_contrast(photo_k, mb_c, s), flow)
    grid = np.zeros_like(ma)
    grid[::stride, ::stride] = True
    inner = cv2.erode((ma & mb).astype(np.uint8), np.ones((7, 7), np.uint8)).astype(bool)
    lim = MAX_FLOW_PX * cam_k.width / 512.0
    keep = grid & inner & ok & (np.linalg.norm(g, axis=-1) <= lim)
    rows, cols = np.nonzero(keep)
    face = rc["face_id"][rows, cols].astype(np.int64)
    pos = rc["position"][rows, cols].astype(np.float64)
    pix = np.stack([cols, rows], 1).astype(np.float64)
    tgt = pix + g[rows, cols].astype(np.float64)
    # the photo-k target must still be on photo k's face
    ti = np.clip(np.rint(tgt).astype(np.int64), 0, [cam_k.width - 1, cam_k.height - 1])
    sel = mb[ti[:, 1], ti[:, 0]]
    nrm = face_normals(mesh, face)
    sel &= facing_cosine(nrm, pos, cam_k) >= MIN_COS
    sel &= facing_cosine(nrm, pos, cam_j) >= MIN_COS
    uvj = cam_j.project(pos)
    sel &= np.all(np.isfinite(uvj), 1)
    if sel.any():
        hj = raycast_pixels(mesh, cam_j, np.where(sel[:, None], uvj, 0.0))
        sel &= hj["mask"] & (np.linalg.norm(np.nan_to_num(hj["position"]) - pos, axis=1)
                             <= VISIBLE_TOL_M)
    X, ang = triangulate(cam_j, np.nan_to_num(uvj), cam_k, tgt)
    sel &= ang >= MIN_RAY_ANGLE_DEG
    z = cam_k.to_camera(pos)[:, 2]
    smp = SemSamples(face[sel].astype(np.int32), rc["bary"][rows, cols][sel].astype(np.float32),
                     pix[sel])
    d = np.linalg.norm(tgt[sel] - pix[sel], axis=1)
    both = ma & mb
    info = {"samples": int(sel.sum()),
            "flow_ok_frac": round(float(ok[both].mean()) if both.any() else 0.0, 4),
            "parallax_median_px": round(float(np.median(d)), 3) if len(d) else None,
            "parallax_p90_px": round(float(np.percentile(d, 90)), 3) if len(d) else None}
    r = ((X - pos) * nrm).sum(1)[sel]
    info["depth_change_median_mm"] = round(float(1e3 * np.median(np.abs(r))), 3) if len(r) else None
    return XViewPair(src, dst, smp, tgt[sel], uvj[sel], X[sel], nrm[sel],
                     cam_k.fx / np.maximum(z[sel], 1e-6), info)
