"""Rigid camera alignment of the template to one photo (§4.1, L_rigid).

Two steps, both in the **head frame** of :mod:`mitsuface.types` (the template's frame; the
subject's head is assumed to sit where the template sits, so a camera pose is a
:class:`~mitsuface.camera.Camera` with the capture's intrinsics and a head-frame extrinsic):

* :func:`initial_pose` — least-squares PnP between the photo's MediaPipe landmarks ζ(I) and the
  template's stored landmark points (:func:`mitsuface.detect_landmarks.template_landmark_points`):
  EPnP for the start, then OpenCV's iterative solver and a Levenberg–Marquardt refinement of

      L_PnP(R, t) = Σ_l |π(K (R X_l + t)) − ζ(I)_l|²                                  (px²)

* :func:`refine_pose_sliding` — the paper's *sliding* landmark loss

      L_rigid = Σ_l |ζ(Ψ(v, T, L^a, T_cam))_l − ζ(I^R)_l|²

  the tracker is run on the render Ψ of the current geometry ``v`` and texture ``T`` under
  ambient light ``L^a`` (the paper: ambient suffices) from the current camera ``T_cam``, so that
  the tracker's own bias on a face (where it puts a jaw-line point on a profile, say) is the same
  on both sides. The render landmarks are ray-cast onto the surface
  (:func:`mitsuface.render.raycast_pixels`), which gives the 3-D points X_l on the mesh that the
  tracker *sees* as landmark l from this pose; those are matched with the photo's landmarks by
  MediaPipe index and PnP is solved again from the current pose. Each iteration is one
  Gauss–Newton-like step of L_rigid; the loop stops when the pose moves by less than
  :data:`STOP_DEG` and :data:`STOP_MM` (camera centre) or after ``iters`` iterations.

* :func:`fit_identity_and_poses` — bundle adjustment over **all** views at once: the head is one
  rigid shape shared by the views, the template fitted to the landmarks by its identity basis
  (the ``n_identity`` largest targets at the landmarks) while every view keeps its own pose:

      L_BA(w, {R_i, t_i}) = Σ_i Σ_l |π(K_i (R_i X_l(w) + t_i)) − ζ(I_i)_l|² / σ_px² + Σ_k w_k² / σ_w²
      X_l(w) = Σ_k bary_lk · (N₀ + N·w)[face_l, k]

  (scipy ``least_squares``, started from per-view :func:`initial_pose`).

* :func:`refine_poses_regions` — dense, landmark-free alignment of that head and every pose to
  the photos' *regions*: ICP of the render's region outlines (face silhouette, nose, lips, eyes;
  :data:`REGION_TERMS`) onto the photo's, through signed distance maps, identity and poses
  jointly by Gauss–Newton (L_reg in its docstring). The photo's regions must not come from the
  landmarks (they would carry the tracker's bias back in): the silhouette is the GrabCut one of
  :func:`mitsuface.segment_face.segment_face`, lips and eyes are re-found by colour
  (:func:`colour_regions`, GrabCut seeded by the render at the current pose); only the nose (no
  colour edge) is the landmark-built one. ``align_capture`` runs it after the joint fit.

Measured on seeds 1–10 at 512 px (cached landmarks, front/±45°): the rotation error is dominated
by the tracker, not the template's shape — PnP on the subject's *true* surface points still has a
median of 2.3–3.5° (front pitch up to 13°), the same MediaPipe indices sit 3–7 px RMS away from
where the truth camera projects the subject's points, and that offset is subject-specific (a
leave-one-out per-landmark bias correction gains < 0.8°). Stable-point subsets (no face oval, no
lips, no lower face) and robust losses change the median by < 0.5° either way. The joint identity
fit gains a little (3.3/3.5/4.3° → see README); sliding on the neutral template loses (3.3° → 3.7°).
Cross-view texture sliding (:func:`refine_poses_crossview`) on the joint fit, same seeds, medians
front / ±45°: 2.53 / 3.67 / 3.65° → 2.96 / 4.29 / 2.70° (not adopted by ``align_capture``).
The dense region stage (:func:`refine_poses_regions`, adopted), seeds 1–10 at 512 px, 5 views,
medians joint → dense (with :data:`FACE_LABEL_EDGE_WEIGHT` 0.3): rotation front / left 45° /
right 45° 1.97 / 3.50 / 2.93° → 1.48 / 1.82 / 1.40°, translation |t| 11.5 / 18.5 / 18.5 →
9.6 / 8.9 / 8.9 mm, camera centre 21.9 / 34.9 / 28.2 → 19.3 / 16.8 / 14.3 mm; ±90° 5.06 / 3.17°
→ 3.13 / 1.71°
(``benchmarks/results/align.json``; its floor, ~1–1.5°, is the photo segmentation: with truth
segmentations an earlier version reached 0.7–1.3°).

Front-view diagnosis (``benchmarks/align.py --diag``, align_front_diag.json; runs
align_bench2 seeds 1–10): the front rotation error is almost pure **pitch** (camera-frame rotation
vector, median |x, y, z| 2.16 / 0.33 / 0.34°, mean pitch +2.0°; the tracker's own bias: PnP on
the subject's true surface +3.3°, joint fit +1.1°). In the head gauge Δy is that pitch about a
pivot ≈ 13 cm in front of the head origin, i.e. at the face (Δy = −2.29 mm/° × pitch, r = −0.995),
and Δz is the scale/depth ambiguity of the fitted head (predicted (1/s − 1)·z₀ from its face-crop
scale s: r = 0.77; in a similarity gauge the front Δz median falls 6.0 → 1.7 mm, |Δt| 7.9 → 6.4 mm).
The photo silhouette errs at its label edges on skin (top 5.6 px too high into the scalp, bottom
4.1 px too low into the neck, sides < 1 px), and the dense stage's change of the pitch follows the
chin/neck error (r = −0.72). Down-weighting those label edges (:data:`FACE_LABEL_EDGE_WEIGHT` 0.3,
frontal views only) on all 10 seeds, paired with a rerun of the current code: front rotation median
2.01 → 1.51° (head-aligned 1.86 → 1.55°), but 4 of 10 seeds worse, mean 2.38 → 2.24°, front
|Δt| 9.2 → 9.5 mm, right 45° head-aligned |Δt| 3.8 → 4.9 mm; left 45° rotation 2.04 → 1.84°.
Adopted (weight 0.3 in frontal views, the default since session 5): it lowers the median and the
mean of the front rotation and brings the 0°/45° rotation medians under 2°; the translations stay
where they were (see align.json for the full rerun). On every view (±45° too) it makes the ±45°
views worse, and at 0 a profile diverges, so it stays frontal-only.

Units: rotations in degrees at the API, positions in metres (diagnostics in mm), pixels in the
OpenCV convention of :mod:`mitsuface.camera`.
"""
from __future__ import annotations

import numpy as np

from mitsuface.camera import Camera
from mitsuface.types import Landmarks, Mesh

#: Convergence of the sliding refinement: pose change below both (degrees, millimetres).
STOP_DEG, STOP_MM = 0.1, 0.5
#: Samples per pixel of the ambient render the tracker runs on.
RENDER_SPP = 16
#: MediaPipe indices used by the sliding step (default: all 478; see refine_pose_sliding).
SLIDING_LANDMARKS = slice(None)
#: Background of that render (linear grey), composited with the ray-cast mask.
RENDER_BACKGROUND = 0.35


def rotation_angle_deg(Ra: np.ndarray, Rb: np.ndarray) -> float:
    """Geodesic angle (degrees) between two (3, 3) rotations: acos((tr(Ra Rbᵀ) − 1) / 2)."""
    c = (np.trace(np.asarray(Ra) @ np.asarray(Rb).T) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def pose_change(a: Camera, b: Camera) -> tuple[float, float]:
    """(rotation change in degrees, camera-centre change in mm) between two cameras."""
    return rotation_angle_deg(a.R, b.R), float(np.linalg.norm(a.center - b.center) * 1e3)


def camera_set_map(src: dict, dst: dict, views) -> tuple:
    """The rigid head-frame map (Q, d), x' = Q x + d, that best carries the cameras ``src[v]``
    onto ``dst[v]`` over ``views`` ({view: Camera}): Q the chordal mean of R_dstᵀ R_src (an
    orthogonal Procrustes fit, det +1), d the mean of c_dst − Q c_src over the camera centres c.
    A camera moved with the head frame keeps its view of the head: :func:`moved_camera`.
    Returns ``(Q (3, 3), d (3,) m, worst rotation of a moved src camera against its dst, deg)``."""
    M = sum(np.asarray(dst[v].R).T @ np.asarray(src[v].R) for v in views)
    U, _, Wt = np.linalg.svd(M)
    Q = U @ np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Wt))]) @ Wt
    d = np.mean([dst[v].center - Q @ src[v].center for v in views], axis=0)
    worst = max(rotation_angle_deg(moved_camera(src[v], Q, d).R, dst[v].R) for v in views)
    return Q, d, worst


def moved_camera(camera: Camera, Q: np.ndarray, d: np.ndarray) -> Camera:
    """``camera`` after its head frame is mapped by x' = Q x + d: R' = R Qᵀ, centre c' = Q c + d
    (t' = −R' c'); the image of a head point x, moved to x', is unchanged."""
    R = np.asarray(camera.R) @ np.asarray(Q).T
    return Camera(camera.K, camera.width, camera.height, R, -R @ (np.asarray(Q) @ camera.center + d))


def head_yaw_from_camera(camera: Camera) -> float:
    """Head yaw ψ (degrees) of a view whose head-frame camera is ``camera``.

    The phone is held in front of the subject (world +Z) for every view while the head turns, so
    the camera's viewing direction in the head frame is ``−(sin ψ, ·, cos ψ)`` (the same as
    :func:`mitsuface.synth.view_camera`): ψ = atan2(−f_x, −f_z) with f = the camera's +z axis.
    """
    f = camera.R[2]
    return float(np.degrees(np.arctan2(-f[0], -f[2])))


def yawed_camera(camera: Camera, yaw_deg: float) -> Camera:
    """Head-frame camera of the same (world-fixed) phone after the head turned by ``yaw_deg``
    more: head → world is ``G = R_y(−ψ)`` so ``R_h = R G``, ``t_h = t`` (a pose prior)."""
    a = np.radians(-float(yaw_deg))
    G = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    return Camera(camera.K, camera.width, camera.height, camera.R @ G, camera.t)


def _solve_pnp(points_3d: np.ndarray, pixels: np.ndarray, K: np.ndarray, guess=None):
    """(R (3, 3), t (3,)) minimising the reprojection error, optionally from ``guess`` (R, t)."""
    import cv2
    X = np.ascontiguousarray(points_3d, np.float64).reshape(-1, 1, 3)
    x = np.ascontiguousarray(pixels, np.float64).reshape(-1, 1, 2)
    K = np.asarray(K, np.float64)
    dist = np.zeros(4)
    if guess is None:
        ok, rvec, tvec = cv2.solvePnP(X, x, K, dist, flags=cv2.SOLVEPNP_EPNP)
        if not ok:
            raise RuntimeError("solvePnP (EPnP) failed")
        # Accept EPnP's sign only if the head is in front of the camera.
        ok, rvec, tvec = cv2.solvePnP(X, x, K, dist, rvec, tvec, useExtrinsicGuess=True,
                                      flags=cv2.SOLVEPNP_ITERATIVE)
    else:
        rvec = cv2.Rodrigues(np.asarray(guess[0], np.float64))[0]
        tvec = np.asarray(guess[1], np.float64).reshape(3, 1).copy()
        ok, rvec, tvec = cv2.solvePnP(X, x, K, dist, rvec, tvec, useExtrinsicGuess=True,
                                      flags=cv2.SOLVEPNP_ITERATIVE)
    if not ok:
        raise RuntimeError("solvePnP (iterative) failed")
    rvec, tvec = cv2.solvePnPRefineLM(X, x, K, dist, rvec, tvec,
                                      (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 100, 1e-12))
    R = cv2.Rodrigues(rvec)[0]
    U, _, Vt = np.linalg.svd(R)
    return U @ Vt, tvec.reshape(3)


def _rms_px(R, t, K, X, x) -> float:
    pc = X @ R.T + t
    uv = (pc[:, :2] / pc[:, 2:3]) * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
    return float(np.sqrt(((uv - x) ** 2).sum(1).mean()))


def initial_pose(landmarks: Landmarks, template, K: np.ndarray, vertices=None):
    """Least-squares PnP of the photo's landmarks against the template's landmark points.

    landmarks: :class:`Landmarks` of the photo (MediaPipe 478, OpenCV pixels).
    template:  :class:`~mitsuface.types.Template` whose stored correspondence gives the 3-D points.
    K:         (3, 3) intrinsics (pixels). vertices: optional (V, 3) deformed vertices, metres.
    Returns ``(R (3, 3), t (3,))`` world(head) → camera, metres (EPnP start, iterative, LM).
    """
    from mitsuface.detect_landmarks import template_landmark_points
    idx, X = template_landmark_points(template, vertices)
    if landmarks.xy.shape[0] <= idx.max():
        raise ValueError(f"initial_pose(): expected {idx.max() + 1}+ landmarks "
                         f"({landmarks.tracker}), got {landmarks.xy.shape[0]}")
    x = landmarks.xy[idx]
    ok = np.all(np.isfinite(x), axis=1)
    if ok.sum() < 6:
        raise ValueError(f"initial_pose(): only {int(ok.sum())} finite landmarks, need 6")
    R, t = _solve_pnp(X[ok], x[ok], K)
    if (X[ok] @ R.T + t)[:, 2].min() <= 0:
        raise RuntimeError("initial_pose(): PnP put the head behind the camera")
    return R, t


def render_for_tracker(mesh: Mesh, albedo: np.ndarray, camera: Camera, spp: int = RENDER_SPP,
                       seed: int = 0):
    """(H, W, 3) uint8 sRGB: Ψ(v, T, L^a, T_cam) over a grey background, and the (H, W) bool mask."""
    from mitsuface.imageio import linear_to_srgb8
    from mitsuface.render import raycast, render
    img = render(mesh, albedo, camera, "ambient", spp=spp, seed=seed)
    mask = raycast(mesh, camera)["mask"]
    img = np.where(mask[..., None], img, RENDER_BACKGROUND)
    return linear_to_srgb8(img), mask


def refine_pose_sliding(photo_rgb8: np.ndarray, mesh: Mesh, albedo: np.ndarray, camera: Camera,
                        iters: int = 5, photo_landmarks: Landmarks | None = None,
                        landmark_set=None):
    """Sliding landmark refinement of ``camera`` (§4.1, L_rigid; see the module docstring).

    photo_rgb8: (H, W, 3) uint8 sRGB photo, H, W = camera.height, camera.width.
    mesh:       current geometry (head frame, metres); albedo (h, w, 3) float32 linear RGB.
    camera:     start pose (e.g. from :func:`initial_pose`) with the capture's intrinsics.
    photo_landmarks: the photo's landmarks (detected here when None).
    Returns ``(camera, diagnostics)``: the pose with the lowest L_rigid among the iterates
    (the tracker's sub-pixel jitter between renders makes the fixed-point iteration wander by a
    few tenths of a degree, so the last iterate is not necessarily the best), and one dict per
    iteration (``n_points``, ``L_rigid_rms_px`` at that iteration's pose, ``rms_px_after_pnp``,
    ``delta_deg``, ``delta_mm``, ``status``). ``iters`` PnP steps cost ``iters + 1`` renders (the
    last one evaluates the final step). A render without a detectable face stops the loop
    (status ``no_face_in_render``); the start pose is kept if nothing beat it.
    """
    from mitsuface.detect_landmarks import as_rgb8, detect_landmarks
    from mitsuface.render import raycast_pixels
    photo = as_rgb8(photo_rgb8, "refine_pose_sliding()")
    if photo.shape[:2] != (camera.height, camera.width):
        raise ValueError(f"refine_pose_sliding(): photo is {photo.shape[1]}x{photo.shape[0]}, "
                         f"camera is {camera.width}x{camera.height}")
    lm_photo = photo_landmarks if photo_landmarks is not None else detect_landmarks(photo)
    if lm_photo is None:
        raise ValueError("refine_pose_sliding(): no face found in the photo")
    use = np.zeros(len(lm_photo.xy), bool)
    use[SLIDING_LANDMARKS if landmark_set is None else landmark_set] = True
    diag, cam = [], camera
    best = (np.inf, camera)
    for it in range(iters + 1):
        rgb, _ = render_for_tracker(mesh, albedo, cam, seed=0)
        lm_r = detect_landmarks(rgb)
        if lm_r is None:
            diag.append({"iter": it, "status": "no_face_in_render"})
            break
        hit = raycast_pixels(mesh, cam, lm_r.xy)
        ok = hit["mask"] & np.all(np.isfinite(lm_photo.xy), axis=1) & use
        if ok.sum() < 6:
            diag.append({"iter": it, "status": "too_few_points", "n_points": int(ok.sum())})
            break
        X, x = hit["position"][ok], lm_photo.xy[ok]
        # The ray-cast points project exactly onto the render's landmarks, so this is
        # sqrt(L_rigid / n) at the current pose.
        rms_now = _rms_px(cam.R, cam.t, cam.K, X, x)
        rec = {"iter": it, "n_points": int(ok.sum()), "L_rigid_rms_px": round(rms_now, 4)}
        current_is_best = rms_now < best[0]
        if current_is_best:
            best = (rms_now, cam)
        if it == iters:
            rec["status"] = "evaluated"
            diag.append(rec)
            break
        R, t = _solve_pnp(X, x, cam.K, guess=(cam.R, cam.t))
        new = Camera(cam.K, cam.width, cam.height, R, t)
        d_deg, d_mm = pose_change(cam, new)
        rec.update(rms_px_after_pnp=round(_rms_px(R, t, cam.K, X, x), 4),
                   delta_deg=round(d_deg, 5), delta_mm=round(d_mm, 4))
        cam = new
        converged = d_deg < STOP_DEG and d_mm < STOP_MM
        rec["status"] = "converged" if converged else "step"
        diag.append(rec)
        if converged:
            if current_is_best:  # the step moved it by less than the tolerance: take it
                best = (rms_now, cam)
            break
    return best[1], diag


def align_view(photo_rgb8: np.ndarray, template, albedo: np.ndarray, K: np.ndarray,
               mesh: Mesh | None = None, iters: int = 5, prior: Camera | None = None,
               landmarks: Landmarks | None = None):
    """Initial PnP (or ``prior`` when given) then sliding refinement for one photo.

    Returns ``(camera, info)`` with ``info = {"initial": Camera, "sliding": [diagnostics]}``.
    Raises ValueError when no face is found in the photo and there is no prior.
    """
    from mitsuface.detect_landmarks import as_rgb8, detect_landmarks
    photo = as_rgb8(photo_rgb8, "align_view()")
    h, w = photo.shape[:2]
    mesh = template.mesh if mesh is None else mesh
    lm = landmarks if landmarks is not None else detect_landmarks(photo)
    if prior is not None:
        cam0 = prior
    else:
        if lm is None:
            raise ValueError("no face found")
        R, t = initial_pose(lm, template, K, mesh.vertices)
        cam0 = Camera(K, w, h, R, t)
    if lm is None:
        return cam0, {"initial": cam0, "sliding": [{"iter": 0, "status": "no_face_in_photo"}]}
    cam, diag = refine_pose_sliding(photo, mesh, albedo, cam0, iters=iters, photo_landmarks=lm)
    return cam, {"initial": cam0, "sliding": diag}


#: Joint identity + pose fit: number of identity targets (largest RMS at the landmarks), the prior
#: σ of their weights (unitless, the basis is in metres per unit weight) and the landmark σ (px).
BA_N_IDENTITY, BA_SIGMA_W, BA_SIGMA_PX = 30, 0.05, 3.0


def _landmark_basis(template):
    """(indices (L,), X₀ (L, 3) m, B (K, L, 3) m per unit weight): the correspondence points of
    the neutral template and of every identity target (barycentric, so linear in w)."""
    from mitsuface.detect_landmarks import _load_correspondence, correspondence_path
    from mitsuface.detect_landmarks import template_landmark_points
    idx, X0 = template_landmark_points(template)
    c = _load_correspondence(str(correspondence_path(template.name)))
    tri = template.identity_basis[:, template.mesh.faces[c["face_id"]]].astype(np.float64)
    return idx, X0, np.einsum("lk,nlkj->nlj", c["bary"], tri)


def fit_identity_and_poses(views, template, n_identity: int = BA_N_IDENTITY,
                           sigma_w: float = BA_SIGMA_W, sigma_px: float = BA_SIGMA_PX):
    """Joint fit of the template's identity weights and every view's pose (L_BA above).

    views:    list of ``(Landmarks, Camera)``: the photo's landmarks and a start camera (its
              intrinsics and an initial head-frame pose, e.g. from :func:`initial_pose`).
    template: :class:`~mitsuface.types.Template`.
    Returns ``(w, cameras, info)``: w (K,) float32 identity weights (zero outside the fitted
    subset; ``template.shape(identity=w)`` is the fitted head), the fitted :class:`Camera` per
    view, and ``info`` (``identity_indices``, ``rms_px_before``, ``rms_px_after`` per view, ``cost``).
    """
    from scipy.optimize import least_squares
    from scipy.spatial.transform import Rotation
    if not views:
        raise ValueError("fit_identity_and_poses(): no views")
    idx, X0, B = _landmark_basis(template)
    mag = np.sqrt((B ** 2).sum(2).mean(1))
    sel = np.sort(np.argsort(-mag)[:max(0, min(int(n_identity), len(mag)))])
    Bs, nk = B[sel], len(sel)
    obs = []
    for lm, cam in views:
        if lm.xy.shape[0] <= idx.max():
            raise ValueError(f"fit_identity_and_poses(): expected {idx.max() + 1}+ landmarks, "
                             f"got {lm.xy.shape[0]}")
        x = lm.xy[idx]
        ok = np.all(np.isfinite(x), axis=1)
        obs.append((x[ok], ok, cam))

    def project(X, q, K):
        pc = X @ Rotation.from_rotvec(q[:3]).as_matrix().T + q[3:]
        return pc[:, :2] / pc[:, 2:3] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]

    def residuals(p):
        w = p[:nk]
        X = X0 + np.tensordot(w, Bs, 1)
        r = [((project(X[ok], p[nk + 6 * i: nk + 6 * i + 6], cam.K) - x) / sigma_px).ravel()
             for i, (x, ok, cam) in enumerate(obs)]
        return np.concatenate(r + [w / sigma_w])

    p0 = np.concatenate([np.zeros(nk)] + [np.r_[Rotation.from_matrix(c.R).as_rotvec(), c.t]
                                          for _, _, c in obs])
    sol = least_squares(residuals, p0, x_scale="jac", max_nfev=200)
    cams, before, after = [], [], []
    X = X0 + np.tensordot(sol.x[:nk], Bs, 1)
    for i, (x, ok, cam) in enumerate(obs):
        q = sol.x[nk + 6 * i: nk + 6 * i + 6]
        R = Rotation.from_rotvec(q[:3]).as_matrix()
        cams.append(Camera(cam.K, cam.width, cam.height, R, q[3:].copy()))
        before.append(round(_rms_px(cam.R, cam.t, cam.K, X0[ok], x), 4))
        after.append(round(_rms_px(R, q[3:], cam.K, X[ok], x), 4))
    w = np.zeros(len(template.identity_names), np.float32)
    w[sel] = sol.x[:nk]
    return w, cams, {"identity_indices": sel.tolist(), "rms_px_before": before,
                     "rms_px_after": after, "cost": float(sol.cost), "status": int(sol.status)}


#: Cross-view sliding (§4.1/§4.4 "texture from the previous iteration"): texture size of the
#: per-view photon projections, sliding iterations per view and alternation rounds.
CROSSVIEW_TEXTURE_SIZE, CROSSVIEW_ITERS, CROSSVIEW_ROUNDS = 512, 3, 1


def project_view_texture(photo_rgb8: np.ndarray, mesh: Mesh, camera: Camera, albedo: np.ndarray,
                         texture_size: int = CROSSVIEW_TEXTURE_SIZE):
    """Surrogate texture of one photo on ``mesh`` from ``camera`` (photon mapping, no warp).

    photo_rgb8: (H, W, 3) uint8 sRGB; albedo: (h, w, 3) float32 linear, kept where the photo
    says nothing. Returns ``(texture (T, T, 3) float32 linear, coverage (T, T) float32 in [0, 1])``
    (lighting baked in: render it under ambient light).
    """
    import cv2
    from mitsuface.imageio import srgb_decode
    from mitsuface.project_photons import project_photons
    T = int(texture_size)
    prev = cv2.resize(np.asarray(albedo, np.float32), (T, T), interpolation=cv2.INTER_AREA)
    img = srgb_decode(np.asarray(photo_rgb8, np.float32) / 255.0).astype(np.float32)
    tex, cov = project_photons(img, mesh, camera, T, prev)
    # Uncovered texels: the default albedo toned to the photo's skin (per-channel median ratio
    # over well-covered texels), so the tracker does not see a seam where the photo ends.
    # tex = cov·photo + (1 − cov)·prev exactly (project_photons), so swapping prev is exact.
    well = cov > 0.9
    if well.sum() > 100:
        gain = np.median(tex[well], 0) / np.maximum(np.median(prev[well], 0), 1e-4)
        tex = tex + (1.0 - cov)[..., None] * (prev * gain - prev)
    return tex.astype(np.float32), cov


def blend_textures(textures) -> np.ndarray:
    """Coverage-weighted mean of ``[(texture (T, T, 3), coverage (T, T))]`` (plain mean where no
    view covers a texel: each texture's own toned fill). Returns (T, T, 3) float32 linear RGB."""
    num = sum((c[..., None] + 1e-3) * tx for tx, c in textures)
    den = sum(c[..., None] + 1e-3 for _, c in textures)
    return (num / den).astype(np.float32)


def refine_poses_crossview(views: dict, mesh: Mesh, albedo: np.ndarray, front: str = "front",
                           iters: int = CROSSVIEW_ITERS, rounds: int = CROSSVIEW_ROUNDS,
                           texture_size: int = CROSSVIEW_TEXTURE_SIZE):
    """Cross-view texture sliding (§4.1 L_rigid with T = the surrogate texture of *another* view).

    A texture projected from a view's own (wrong) pose and rendered from that same pose
    reproduces the photo, so the tracker finds the photo's landmarks again and L_rigid cannot
    move the pose; the information is in the mismatch between one view's texture and another
    view's photo. So, as the paper orders it (front first, then the others use it):

    1. T_front = photon projection of the front photo from its current pose; every other view is
       slid (:func:`refine_pose_sliding`) rendering ``mesh`` with T_front;
    2. T_side = coverage-weighted mean of the other views' projections from their new poses; the
       front view is slid with T_side. ``rounds`` > 1 repeats 1–2 from the new poses.

    views: ``{name: (photo (H, W, 3) uint8 sRGB, Landmarks, Camera start pose)}`` (views whose
    photo has no landmarks must be left out); mesh: the fitted head (head frame, metres);
    albedo: (h, w, 3) float32 linear default texture for uncovered texels.
    Returns ``({name: Camera}, {name: [sliding diagnostics per round]})``; without a ``front``
    view (or with it alone) the start poses are returned unchanged.
    """
    cams = {v: c for v, (_, _, c) in views.items()}
    diag = {v: [] for v in views}
    others = [v for v in views if v != front]
    if front not in views or not others:
        return cams, diag
    for _ in range(max(0, int(rounds))):
        photo, lm, _ = views[front]
        T_front = project_view_texture(photo, mesh, cams[front], albedo, texture_size)
        for v in others:
            cams[v], d = refine_pose_sliding(views[v][0], mesh, T_front[0], cams[v], iters=iters,
                                             photo_landmarks=views[v][1])
            diag[v].append(d)
        T_side = blend_textures([project_view_texture(views[v][0], mesh, cams[v], albedo,
                                                      texture_size) for v in others])
        cams[front], d = refine_pose_sliding(photo, mesh, T_side, cams[front], iters=iters,
                                             photo_landmarks=lm)
        diag[front].append(d)
    return cams, diag


# ------------------------------------------------------------------ dense region alignment
#: Region terms of :func:`refine_poses_regions`: name → SEG labels (None: the face silhouette,
#: every label ≥ 1). Lips are one region (upper/lower lip have the same colour).
REGION_TERMS = {"face": None, "nose": (2,), "lips": (3, 4), "eye_left": (8,), "eye_right": (9,)}
#: Regions whose photo outline :func:`colour_regions` re-finds by colour (GrabCut), landmark-free.
COLOUR_REGIONS = ("lips", "eye_left", "eye_right")
#: Dense stage: identity targets, prior σ of their weights, Huber scale (px), outer (re-ray-cast)
#: and Gauss–Newton iterations, rounds of re-segmenting the photo from the refined poses.
DENSE_N_IDENTITY, DENSE_SIGMA_W, DENSE_HUBER_PX = 30, 0.05, 1.5
DENSE_OUTER, DENSE_GN, DENSE_ROUNDS = 6, 8, 2
#: Per-region weight of the L_reg terms (missing: 1). The photo's nose is the landmark-built one
#: of segment_face (it carries the tracker's pitch bias); 1 keeps it a full term.
DENSE_REGION_WEIGHTS = {"nose": 1.0}
#: Band (fraction of the face size √area) around a render region that GrabCut may move its edge in.
COLOUR_BAND = 0.05
#: Weight (relative to 1 for an occluding contour against the background) of the face-silhouette
#: outline pixels of the render that are a *label edge on the surface* — the outside 4-neighbour
#: is still the head (scalp above the forehead, neck below the chin), not background. On the
#: photo that edge is skin against skin / scalp: the segmentation puts it from its prior, not
#: from a colour edge (seeds 1–10 front: photo outline 5.6 px too high at the top, 4.1 px too
#: low at the bottom, vs 0.5 px at the sides; benchmarks/results/align_front_diag.json).
FACE_LABEL_EDGE_WEIGHT = 0.3
#: ... applied only to views within this head yaw (degrees) of frontal (the start pose's
#: :func:`head_yaw_from_camera`): there both label edges face the camera and are the only outline
#: that fixes the pitch; in turned views the contour against the background does (weighting the
#: label edges of the ±45° views too made them worse: align_front_diag.json ``dense_trials``).
FACE_LABEL_EDGE_MAX_YAW_DEG = 25.0


def _signed_distance(mask: np.ndarray) -> np.ndarray:
    """(H, W) float64 signed distance (px), zero on the centres of ``mask``'s outline pixels
    (those with a 4-neighbour outside, as :func:`_inner_boundary`), > 0 outside, < 0 deeper
    inside: the level the render's outline pixel centres must land on (no ½-px shrink bias)."""
    from scipy.ndimage import distance_transform_edt
    return np.where(mask, 1.0 - distance_transform_edt(mask), distance_transform_edt(~mask))


def _inner_boundary(m: np.ndarray) -> np.ndarray:
    """(H, W) bool: pixels of ``m`` with a 4-neighbour outside ``m``."""
    b = np.zeros_like(m)
    b[:-1] |= m[:-1] & ~m[1:]
    b[1:] |= m[1:] & ~m[:-1]
    b[:, :-1] |= m[:, :-1] & ~m[:, 1:]
    b[:, 1:] |= m[:, 1:] & ~m[:, :-1]
    return b & m


def _label_edge(m: np.ndarray, hit: np.ndarray) -> np.ndarray:
    """(H, W) bool: pixels of ``m`` with a 4-neighbour outside ``m`` that is still on the surface
    (``hit``): an outline that is a label edge on the head (e.g. forehead/scalp, chin/neck), not an
    occluding contour against the background."""
    o = hit & ~m
    e = np.zeros_like(m)
    e[:-1] |= o[1:]
    e[1:] |= o[:-1]
    e[:, :-1] |= o[:, 1:]
    e[:, 1:] |= o[:, :-1]
    return e & m


def region_mask(seg: np.ndarray, name: str) -> np.ndarray:
    """(H, W) bool region ``name`` of :data:`REGION_TERMS` in a SEG label map."""
    labels = REGION_TERMS[name]
    return seg > 0 if labels is None else np.isin(seg, labels)


def _grabcut_roi(photo_rgb8, sure_fg, probable_fg, sure_bg, iters: int = 4) -> np.ndarray:
    import cv2
    mask = np.full(sure_fg.shape, cv2.GC_PR_BGD, np.uint8)
    mask[probable_fg] = cv2.GC_PR_FGD
    mask[sure_bg] = cv2.GC_BGD
    mask[sure_fg] = cv2.GC_FGD
    bgd, fgd = np.zeros((1, 65)), np.zeros((1, 65))
    cv2.setRNGSeed(0)
    cv2.grabCut(np.ascontiguousarray(photo_rgb8[..., ::-1]), mask, None, bgd, fgd, iters,
                cv2.GC_INIT_WITH_MASK)
    return (mask == cv2.GC_FGD) | (mask == cv2.GC_PR_FGD)


def colour_regions(photo_rgb8: np.ndarray, render_seg: np.ndarray, silhouette: np.ndarray,
                   band: float = COLOUR_BAND) -> dict:
    """Landmark-free photo outlines of the :data:`COLOUR_REGIONS` (lips, eyes), by colour.

    For each region, OpenCV GrabCut (colour GMMs) on a box around it, seeded by the render's
    region at the current pose: sure foreground = the region eroded by band/2, probable = the
    region dilated by ``band`` × face size, sure background = outside that. The edge then sits
    where the photo's colour changes (lip red, sclera/iris against skin), not where the tracker
    put its landmarks. photo_rgb8: (H, W, 3) uint8 sRGB; render_seg: (H, W) uint8 SEG labels of
    the render; silhouette: (H, W) bool photo face mask. Returns {name: (H, W) bool} for the
    regions the render shows.
    """
    import cv2
    scale = np.sqrt(max(int((render_seg > 0).sum()), 1))
    r = max(2, int(band * scale))
    disk = lambda k: cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * k + 1, 2 * k + 1))  # noqa: E731
    out = {}
    for name in COLOUR_REGIONS:
        m = region_mask(render_seg, name).astype(np.uint8)
        if m.sum() < 20:
            continue
        outer = cv2.dilate(m, disk(r)).astype(bool)
        sure = cv2.erode(m, disk(max(1, r // 2))).astype(bool)
        if sure.sum() < 5:
            sure = cv2.erode(m, disk(1)).astype(bool)
        if sure.sum() < 3:
            continue
        ys, xs = np.nonzero(cv2.dilate(m, disk(2 * r)))
        sl = np.s_[max(ys.min() - 2, 0):ys.max() + 3, max(xs.min() - 2, 0):xs.max() + 3]
        fg = np.zeros(m.shape, bool)
        fg[sl] = _grabcut_roi(photo_rgb8[sl], sure[sl], outer[sl] & ~sure[sl], ~outer[sl])
        out[name] = fg & silhouette
    return out


def region_targets(photo_rgb8: np.ndarray, photo_seg: np.ndarray, render_seg: np.ndarray) -> dict:
    """Photo regions for :func:`refine_poses_regions`: the face silhouette and nose of the photo
    segmentation (:func:`mitsuface.segment_face.segment_face`: GrabCut silhouette), lips and
    eyes by :func:`colour_regions` seeded with ``render_seg``. Returns {name: (H, W) bool}."""
    sil = photo_seg > 0
    tg = {"face": sil, "nose": region_mask(photo_seg, "nose")}
    tg.update(colour_regions(photo_rgb8, render_seg, sil))
    return {k: v for k, v in tg.items() if v.sum() >= 20}


def _skew(v: np.ndarray) -> np.ndarray:
    z = np.zeros(len(v))
    return np.stack([np.stack([z, -v[:, 2], v[:, 1]], 1), np.stack([v[:, 2], z, -v[:, 0]], 1),
                     np.stack([-v[:, 1], v[:, 0], z], 1)], 1)


def refine_poses_regions(views, template, identity, n_identity: int = DENSE_N_IDENTITY,
                         sigma_w: float = DENSE_SIGMA_W, huber_px: float = DENSE_HUBER_PX,
                         outer: int = DENSE_OUTER, gn_iters: int = DENSE_GN,
                         label_edge_weight: float | None = None,
                         label_edge_max_yaw: float | None = None):
    """Dense, landmark-free region alignment of the shared head and every view's pose.

    ICP on region outlines: for every view i and region c of :data:`REGION_TERMS` present in
    both, the outline pixels x ∈ ∂_c of the render's segmentation Seg(Ψ_i) are ray-cast to
    surface points X_x(w) (triangle + barycentrics, so linear in the identity weights w) and
    pulled onto the photo's outline of c through its signed distance D_i,c (px):

        L_reg(w, {R_i, t_i}) = Σ_i Σ_c 1/|∂_c| Σ_x ρ(D_i,c(π(K_i (R_i X_x(w) + t_i)))) + Σ_k w_k²/σ_w²

    ρ = Huber (``huber_px``); on the face silhouette an outline pixel whose outside neighbour is
    still the head (a label edge: forehead/scalp, chin/neck) counts ``label_edge_weight`` (default
    :data:`FACE_LABEL_EDGE_WEIGHT`) × 1/|∂_c| in the views whose start pose is within
    ``label_edge_max_yaw`` (default :data:`FACE_LABEL_EDGE_MAX_YAW_DEG`) of frontal; every term of
    region c is scaled by ``DENSE_REGION_WEIGHTS.get(c, 1)``. Levenberg–Marquardt (``gn_iters``
    accepted steps, IRLS weights,
    analytic Jacobian: the signed distance's image gradient × the projection's) with the points
    fixed, then re-ray-cast from the new poses and head (``outer`` times, or until no pose moves
    by 0.02°); the state with the lowest L_reg on freshly ray-cast points is returned (the start
    included), so the stage never ends worse than it began by its own measure.

    views:    list of ``(targets, Camera)``: targets {region name: (H, W) bool photo mask}
              (e.g. :func:`region_targets`), the start camera (e.g. from
              :func:`fit_identity_and_poses`).
    template: :class:`~mitsuface.types.Template`; identity: (K,) start weights (the joint fit).
    Returns ``(w (K,) float32, [Camera], info)`` with ``info["cost"]``: L_reg at the start of
    each outer iteration (fresh points; the first is the start's).
    """
    from scipy.ndimage import map_coordinates
    from scipy.spatial.transform import Rotation
    from mitsuface.render import raycast
    from mitsuface.segment_face import truth_to_seg
    if not views:
        raise ValueError("refine_poses_regions(): no views")
    label_edge_weight = float(FACE_LABEL_EDGE_WEIGHT if label_edge_weight is None
                              else label_edge_weight)
    if not label_edge_weight >= 0.0:
        from mitsuface.errors import InputError
        raise InputError(f"refine_poses_regions(): label_edge_weight must be ≥ 0, got {label_edge_weight}")
    label_edge_max_yaw = float(FACE_LABEL_EDGE_MAX_YAW_DEG if label_edge_max_yaw is None
                               else label_edge_max_yaw)
    B = template.identity_basis.astype(np.float64)
    w_all = np.asarray(identity, np.float64).copy()
    if w_all.shape != (len(B),):
        raise ValueError(f"refine_poses_regions(): expected ({len(B)},) identity, got {w_all.shape}")
    mag = np.sqrt((B ** 2).sum(2).mean(1))
    sel = np.sort(np.argsort(-mag)[:max(0, min(int(n_identity), len(mag)))])
    Bs, nk = B[sel], len(sel)
    w = w_all[sel].copy()
    w_rest = w_all.copy()
    w_rest[sel] = 0.0
    V0 = template.mesh.vertices.astype(np.float64) + np.tensordot(w_rest, B, 1)
    F = template.mesh.faces
    sdf = []
    for targets, _ in views:
        per = {}
        for name, m in targets.items():
            D = _signed_distance(np.asarray(m, bool))
            gy, gx = np.gradient(D)
            per[name] = (D, gx, gy)
        sdf.append(per)
    cams = [c for _, c in views]
    yaw0 = [head_yaw_from_camera(c) for c in cams]
    Rs, ts = [c.R.copy() for c in cams], [c.t.copy() for c in cams]
    n = nk + 6 * len(cams)
    costs, best = [], (np.inf, w, Rs, ts)
    for it in range(max(0, int(outer)) + 1):   # the last pass only evaluates
        mesh = template.mesh.with_vertices((V0 + np.tensordot(w, Bs, 1)).astype(np.float32))
        data = []
        for i, cam in enumerate(cams):
            rc = raycast(mesh, Camera(cam.K, cam.width, cam.height, Rs[i], ts[i]))
            fid = rc["face_id"]
            reg = np.full(fid.shape, 255, np.uint8)
            reg[fid >= 0] = template.region[fid[fid >= 0]]
            seg_r = truth_to_seg(reg, template.region_names)
            groups = []
            for name, Dg in sdf[i].items():
                m = region_mask(seg_r, name)
                if m.sum() < 20:
                    continue
                b = _inner_boundary(m)
                corner, bary = F[fid[b]], rc["bary"][b].astype(np.float64)
                P0 = np.einsum("nk,nkj->nj", bary, V0[corner])
                PB = np.einsum("nk,mnkj->mnj", bary, Bs[:, corner])
                lam = np.full(len(P0), DENSE_REGION_WEIGHTS.get(name, 1.0) / len(P0))
                if (REGION_TERMS[name] is None and label_edge_weight != 1.0
                        and abs(yaw0[i]) <= label_edge_max_yaw):
                    lam[_label_edge(m, fid >= 0)[b]] *= label_edge_weight
                groups.append((P0, PB, Dg, lam))
            data.append(groups)
        def system(w, Rs, ts, need_jac=True):
            """(cost, H, g) of L_reg at (w, Rs, ts) with this outer iteration's points."""
            H, g = np.zeros((n, n)), np.zeros(n)
            H[:nk, :nk] += np.eye(nk) / sigma_w ** 2
            g[:nk] = w / sigma_w ** 2
            cost = float((w ** 2).sum() / sigma_w ** 2)
            for i, groups in enumerate(data):
                K, R, t, o = cams[i].K, Rs[i], ts[i], nk + 6 * i
                for P0, PB, (D, gx, gy), lam in groups:
                    RX = (P0 + np.tensordot(w, PB, 1)) @ R.T
                    pc = RX + t
                    z = pc[:, 2]
                    crd = [pc[:, 1] / z * K[1, 1] + K[1, 2], pc[:, 0] / z * K[0, 0] + K[0, 2]]
                    r = map_coordinates(D, crd, order=1, mode="nearest")
                    a = np.abs(r)
                    cost += float((lam * np.where(a < huber_px, a ** 2,
                                                  2 * huber_px * a - huber_px ** 2)).sum())
                    if not need_jac:
                        continue
                    du = map_coordinates(gx, crd, order=1, mode="nearest") * K[0, 0]
                    dv = map_coordinates(gy, crd, order=1, mode="nearest") * K[1, 1]
                    drp = np.stack([du / z, dv / z, -(du * pc[:, 0] + dv * pc[:, 1]) / z ** 2], 1)
                    J = np.zeros((len(r), n))
                    J[:, o:o + 3] = -np.einsum("nj,njk->nk", drp, _skew(RX))   # δ: R ← exp(δ) R
                    J[:, o + 3:o + 6] = drp
                    J[:, :nk] = np.einsum("nj,mnj->nm", drp, PB @ R.T)
                    irls = np.where(a < huber_px, 1.0, huber_px / np.maximum(a, 1e-12)) * lam
                    Jw = J * irls[:, None]
                    H += J.T @ Jw
                    g += Jw.T @ r
            return cost, H, g

        def apply(step, w, Rs, ts):
            return (w + step[:nk],
                    [Rotation.from_rotvec(step[nk + 6 * i: nk + 6 * i + 3]).as_matrix() @ R
                     for i, R in enumerate(Rs)],
                    [t + step[nk + 6 * i + 3: nk + 6 * i + 6] for i, t in enumerate(ts)])

        prev = [R.copy() for R in Rs]
        cost, H, g = system(w, Rs, ts)
        costs.append(round(cost, 5))
        if cost < best[0]:
            best = (cost, w.copy(), [R.copy() for R in Rs], [t.copy() for t in ts])
        if it == outer:
            break
        mu = 1e-3
        for _ in range(max(1, int(gn_iters))):          # Levenberg–Marquardt, IRLS Huber
            for _ in range(8):
                step = -np.linalg.solve(H + mu * np.diag(np.diag(H)) + 1e-12 * np.eye(n), g)
                cand = apply(step, w, Rs, ts)
                c_new = system(*cand, need_jac=False)[0]
                if c_new < cost:
                    mu = max(mu / 3.0, 1e-6)
                    break
                mu *= 4.0
            else:
                break
            w, Rs, ts = cand
            cost, H, g = system(w, Rs, ts)
            if np.abs(step[nk:]).max() < 1e-7:
                break
        moved = max(rotation_angle_deg(p, R) for p, R in zip(prev, Rs))
        if moved < 0.02:
            break
    _, w, Rs, ts = best
    w_all = w_rest.copy()
    w_all[sel] = w
    out = [Camera(c.K, c.width, c.height, R, t) for c, R, t in zip(cams, Rs, ts)]
    return w_all.astype(np.float32), out, {"cost": costs, "identity_indices": sel.tolist()}
