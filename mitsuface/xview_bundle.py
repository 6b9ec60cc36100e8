"""Bundle adjustment of the view cameras on the L_xview correspondences (extension of §4.4).

The cross-view flow of :mod:`mitsuface.cross_view` matches, for every ordered pair (j → k), a
pixel of photo j (where camera j sees the surface point x⁰_i of the current mesh, whose colour
photo j's projected texture carries) to a pixel of photo k (where the flow puts that colour).
Those are photo-to-photo correspondences: the mesh only serves to bring the two images close
enough for the flow. Their epipolar geometry fixes the *relative* poses of the cameras (five
degrees of freedom per pair) far more tightly than the landmarks the alignment used, and the
relative poses are what L_xview's triangulation and the refinement need (truth cameras in the
fitted head's frame: −40 % instead of −17.5 % on the held-out seeds, README).

Unknowns: a rigid correction per view, X_c' = ΔR(ω) X_c + τ in its camera frame (ω rad, τ m), and
a 3-D point X_i per correspondence. Residuals (dimensionless, robust Huber at 1):

- reprojection: (Ψ_j(X_i) − u_j,i) / σ_px and (Ψ_k(X_i) − u_k,i) / σ_px;
- gauge: n_i · (X_i − x⁰_i) / σ_mesh (n_i the start normal): the structure as a whole sits on the
  current mesh. Reprojections are blind to one similarity of cameras + points together (7
  degrees of freedom); this weak prior puts that similarity where the points fit the mesh best
  (what "the cameras in the fitted head's frame" means), without bending individual points.
  Views turned about one vertical axis (front, ±45°) also leave a soft direction: the pair's
  relative rotation trades against the depth of the relief (near-affine cameras at 0.5 m). A
  tight prior resolves it with the start mesh's (wrong) relief, so σ_mesh is loose, and the
  pairs into the same view that share a sample pixel are joined into tracks (front ← left45 and
  front ← right45 on the central face: three views, which fix the relief);
- camera prior: ω / σ_ω and τ / σ_τ, very weak (keeps a view with few correspondences in place).

Measured (``benchmarks/xview_bundle_diag.py``, ``benchmarks/results/refine_xview_bundle.json``,
README): on the development seeds the cameras relative to the front one and the triangulated
structure get closer to the truth (structure 0.354 → 0.248 mm median, truth cameras 0.227 mm);
the refinement with them (``[run] xview_bundle``) is lower on 12 of 20 runs over development and
held-out seeds but much worse on one (a 45° camera moved 3.9°); with 1024-px captures (the
alignment at 1024 px) it is lower on 9 of 10 (development 21–25 and fresh 37–41;
``benchmarks/results/refine_capture1024.json``), so ``scenes/refine_xview.toml`` turns it on.

Solved by Levenberg–Marquardt with the points eliminated (each point's 3 × 3 block; the reduced
system has 6 unknowns per view), Huber weights on the reprojections. Units: px at the pair's camera size, metres, radians.
"""
from __future__ import annotations

import numpy as np

from mitsuface.align_rigid import _skew
from mitsuface.camera import Camera

#: Reprojection σ (px at 512 px), gauge σ (m), camera prior σ (rad, m); most points per pair.
#: σ_mesh 50 mm, not 5 mm: the start mesh's relief is wrong, and a tight prior puts that relief
#: into the cameras (test_xview_bundle; development seeds 21–25, README: triangulated-structure
#: median 0.244 mm with 50 mm and tracks, 0.316 mm with 5 mm, 0.354 mm with the aligned cameras).
SIGMA_PX, SIGMA_MESH_M, SIGMA_OMEGA, SIGMA_TAU_M = 1.0, 5e-2, np.radians(5.0), 0.02
MAX_POINTS = 4000
#: :func:`bundle_cameras` keeps the input cameras when the correspondences give fewer points.
MIN_POINTS = 50


def _rot(w: np.ndarray) -> np.ndarray:
    """(..., 3) rotation vectors → (..., 3, 3) matrices."""
    from scipy.spatial.transform import Rotation
    w = np.asarray(w, np.float64)
    return Rotation.from_rotvec(w.reshape(-1, 3)).as_matrix().reshape(w.shape[:-1] + (3, 3))


def corrected(cam: Camera, q: np.ndarray) -> Camera:
    """``cam`` with the correction q = (ω, τ) (6,): R' = ΔR(ω) R, t' = ΔR(ω) t + τ."""
    dR = _rot(np.asarray(q[:3], np.float64))
    return Camera(cam.K, cam.width, cam.height, dR @ cam.R, dR @ cam.t + np.asarray(q[3:], np.float64))


def _obs_jacobians(R, t, K, X, u):
    """Residual u' − u (N, 2) px of points X (N, 3) in cameras (R, t, K) (per point), with the
    Jacobians (N, 2, 6) w.r.t. the camera correction (ω, τ) at 0 and (N, 2, 3) w.r.t. X."""
    xc = np.einsum("nij,nj->ni", R, X) + t
    z = np.maximum(xc[:, 2], 1e-6)
    fx, fy = K[:, 0, 0], K[:, 1, 1]
    r = np.stack([fx * xc[:, 0] / z + K[:, 0, 2], fy * xc[:, 1] / z + K[:, 1, 2]], 1) - u
    P = np.zeros((len(X), 2, 3))
    P[:, 0, 0], P[:, 0, 2] = fx / z, -fx * xc[:, 0] / z ** 2
    P[:, 1, 1], P[:, 1, 2] = fy / z, -fy * xc[:, 1] / z ** 2
    Jc = np.concatenate([P @ -_skew(xc), P], 2)
    return r, Jc, P @ R


def _scatter_sum(index: np.ndarray, values: np.ndarray, n: int) -> np.ndarray:
    """(n, ...) float64 sums of the rows of ``values`` (N, ...) into bins ``index`` (N,):
    ``np.add.at(np.zeros(...), index, values)`` by one ``np.bincount`` per component (the same
    sums, each bin accumulated in input order from 0; many times faster than ``np.add.at``)."""
    flat = np.asarray(values, np.float64).reshape(len(values), -1)
    out = np.empty((n, flat.shape[1]))
    for c in range(flat.shape[1]):
        out[:, c] = np.bincount(index, weights=flat[:, c], minlength=n)
    return out.reshape((n,) + np.shape(values)[1:])


def _tracks(pairs, cams: dict, views: list, mesh, max_points: int, salt: int, merge: bool) -> tuple:
    """Points and observations of the pairs. Each correspondence is one point with two
    observations (view j at target_j, view k at target_k); with ``merge`` the correspondences of
    different pairs that share their destination view k and their sample pixel (the same surface
    point x⁰_i, e.g. front ← left45 and front ← right45 on the front's sample grid) become one
    point seen by all of their views (a track: three views of the central face instead of two).
    Returns (obs_point (O,), obs_view (O,), obs_u (O, 2), X (P, 3) start points, XS (P, 3) mesh
    points x⁰, N (P, 3) normals)."""
    from mitsuface.project_photons import _interp
    key_to_pt, Xs, XSs, Ns = {}, [], [], []
    op, ov, ou = [], [], []
    V64 = mesh.vertices.astype(np.float64)
    for p in pairs:
        if p.src not in cams or p.dst not in cams or not len(p.points):
            continue
        J = len(p.points)
        px = np.asarray(p.samples.pixel, np.float64)
        if J > max_points:
            # a pseudo-random subset keyed by the sample pixel, so that pairs with the same
            # destination keep the same pixels (and their tracks survive the subsetting)
            h = (np.floor(px[:, 0] * 8).astype(np.int64) * 73856093
                 ^ np.floor(px[:, 1] * 8).astype(np.int64) * 19349663 ^ salt) % 1000003
            sel = np.sort(np.argsort(h, kind="stable")[:max_points])
        else:
            sel = np.arange(J)
        xs = _interp(V64, mesh, p.samples.face[sel], p.samples.bary[sel])
        px = px[sel]
        for n, i in enumerate(sel):
            key = (p.dst, round(float(px[n, 0]), 3), round(float(px[n, 1]), 3)) if merge else None
            pt = key_to_pt.get(key) if merge else None
            if pt is None:
                pt = len(Xs)
                Xs.append(p.points[i])
                XSs.append(xs[n])
                Ns.append(p.normals[i])
                if merge:
                    key_to_pt[key] = pt
            op += [pt, pt]
            ov += [views.index(p.src), views.index(p.dst)]
            ou += [p.target_j[i], p.target_k[i]]
    if not Xs:
        return (np.zeros(0, int),) * 2 + (np.zeros((0, 2)),) + (np.zeros((0, 3)),) * 3
    return (np.array(op), np.array(ov), np.asarray(ou, np.float64), np.asarray(Xs, np.float64),
            np.asarray(XSs, np.float64), np.asarray(Ns, np.float64))


def bundle_adjust(cams: dict, pairs, mesh, fixed=(), sigma_px: float = SIGMA_PX,
                  sigma_mesh_m: float = SIGMA_MESH_M, max_points: int = MAX_POINTS,
                  seed: int = 0, iters: int = 30, huber: float = 1.0, merge: bool = True,
                  return_points: bool = False) -> tuple:
    """Cameras re-solved on the L_xview correspondences (module docstring).

    cams: {view: :class:`Camera`} at the size the pairs were computed at; pairs: iterable of
    :class:`mitsuface.cross_view.XViewPair` (src j, dst k, samples of the mesh seen in k,
    target_j (J, 2) px in j, target_k (J, 2) px in k, points (J, 3) m triangulated, normals);
    mesh: the current :class:`Mesh` (the gauge); fixed: views whose camera stays as given (with
    none fixed the mesh prior sets the gauge); max_points: at most this many correspondences per
    pair (a pseudo-random subset keyed by the sample pixel and ``seed``); iters: Levenberg–Marquardt steps (Gauss–Newton on the
    cameras with the points eliminated by their 3 × 3 blocks, Huber weights at ``huber`` σ);
    merge: join the pairs' correspondences into tracks (:func:`_tracks`).
    Returns ``(cams, info)``: the new cameras (same sizes) and per view the rotation (deg) and
    centre (mm) change, with the residual statistics before and after; with ``return_points``
    ``(cams, info, X)``, X (P, 3) m the triangulated structure in the new cameras' frame.
    """
    views = sorted(cams)
    free = [v for v in views if v not in set(fixed)]
    opt, ovw, UO, X, XS, N = _tracks(pairs, cams, views, mesh, max_points, int(seed), merge)
    n = len(X)
    if n == 0 or not free:
        return (dict(cams), {"points": n, "views": {}}) + ((X,) if return_points else ())
    V = len(views)
    R = np.stack([cams[v].R for v in views])
    t = np.stack([cams[v].t for v in views])
    Kv = np.stack([cams[v].K for v in views])
    R0, C0 = R.copy(), np.stack([cams[v].center for v in views])
    isfree = np.array([v in free for v in views])
    q = np.zeros((V, 6))  # accumulated corrections (small-angle sum), for the camera prior
    prior_w = np.array([1 / SIGMA_OMEGA ** 2] * 3 + [1 / SIGMA_TAU_M ** 2] * 3)
    # ordered pairs of observations of the same point (the Schur complement's camera blocks)
    order = np.argsort(opt, kind="stable")
    counts = np.bincount(opt, minlength=n)
    first = np.concatenate([[0], np.cumsum(counts)[:-1]])
    o1, o2 = [], []
    for m in np.unique(counts):
        pts = np.nonzero(counts == m)[0]
        base = first[pts]
        for a in range(m):
            for b in range(m):
                o1.append(order[base + a])
                o2.append(order[base + b])
    o1, o2 = np.concatenate(o1), np.concatenate(o2)
    blk_index = ovw[o1] * V + ovw[o2]

    def residuals(R, t, X):
        r, Jc, Jp = _obs_jacobians(R[ovw], t[ovw], Kv[ovw], X[opt], UO)
        rm = ((X - XS) * N).sum(1)
        return r, Jc, Jp, rm

    def weights(r):
        e = np.linalg.norm(r, axis=1) / sigma_px
        return np.where(e <= huber, 1.0, huber / np.maximum(e, 1e-12)) / sigma_px ** 2

    def cost(r, rm, q):
        e = np.linalg.norm(r, axis=1) / sigma_px
        h = np.where(e <= huber, 0.5 * e ** 2, huber * e - 0.5 * huber ** 2).sum()
        return h + 0.5 * (rm ** 2).sum() / sigma_mesh_m ** 2 + 0.5 * (q[isfree] ** 2 * prior_w).sum()

    res = residuals(R, t, X)
    c = cost(res[0], res[3], q)
    rep0 = np.linalg.norm(res[0], axis=1)
    lam, steps = 1e-3, 0
    wm = 1.0 / sigma_mesh_m ** 2
    for _ in range(iters):
        r, Jc, Jp, rm = res
        w = weights(r)
        pts = np.arange(n)   # each point's prior first, then its observations, as np.add.at sums
        Hpp = _scatter_sum(np.concatenate([pts, opt]), np.concatenate(
            [wm * N[:, :, None] * N[:, None, :], np.einsum("nki,nkj->nij", Jp, Jp) * w[:, None, None]]), n)
        gp = _scatter_sum(np.concatenate([pts, opt]), np.concatenate(
            [wm * N * rm[:, None], np.einsum("nki,nk->ni", Jp, r) * w[:, None]]), n)
        Hpp = Hpp + lam * np.eye(3) * np.trace(Hpp, axis1=1, axis2=2)[:, None, None] / 3
        Hinv = np.linalg.inv(Hpp)
        M = np.einsum("nki,nkj->nij", Jc, Jp) * w[:, None, None]          # (O, 6, 3) H_cp
        MH = M @ Hinv[opt]                                                 # (O, 6, 3)
        blocks = _scatter_sum(np.concatenate([ovw * V + ovw, blk_index]), np.concatenate(
            [np.einsum("nki,nkj->nij", Jc, Jc) * w[:, None, None],
             -np.einsum("nij,nkj->nik", MH[o1], M[o2])]), V * V)
        Hcc = blocks.reshape(V, V, 6, 6).transpose(0, 2, 1, 3).reshape(V * 6, V * 6)
        gcv = _scatter_sum(ovw, np.einsum("nki,nk->ni", Jc, r) * w[:, None]
                           - np.einsum("nij,nj->ni", MH, gp[opt]), V)
        gc = gcv.ravel()
        Hcc = Hcc + np.diag(np.tile(prior_w, V))
        gc = gc + (q * prior_w).ravel()
        Hcc += lam * np.diag(np.diag(Hcc))
        keep = np.repeat(isfree, 6)
        dc = np.zeros(V * 6)
        dc[keep] = np.linalg.solve(Hcc[np.ix_(keep, keep)], -gc[keep])
        d = dc.reshape(V, 6)
        back = _scatter_sum(np.concatenate([pts, opt]),
                            np.concatenate([gp, np.einsum("nji,nj->ni", M, d[ovw])]), n)
        dX = -np.einsum("nij,nj->ni", Hinv, back)
        dR = _rot(d[:, :3])
        R1 = dR @ R
        t1 = np.einsum("vij,vj->vi", dR, t) + d[:, 3:]
        res1 = residuals(R1, t1, X + dX)
        c1 = cost(res1[0], res1[3], q + d)
        if c1 < c:
            R, t, X, q, res, lam, steps = R1, t1, X + dX, q + d, res1, lam / 3, steps + 1
            done = c - c1 < 1e-9 * c
            c = c1
            if done:
                break
        else:
            lam *= 10
            if lam > 1e6:
                break
    r, rm = res[0], res[3]
    rep1 = np.linalg.norm(r, axis=1)
    out, info = dict(cams), {"points": n, "observations": len(opt), "steps": steps, "views": {}}
    info["points_by_views"] = {int(m): int((counts == m).sum()) for m in np.unique(counts)}
    info["reprojection_median_px"] = [round(float(np.median(rep0)), 4), round(float(np.median(rep1)), 4)]
    info["point_to_mesh_median_mm"] = round(float(1e3 * np.median(np.abs(rm))), 4)
    for v in free:
        i = views.index(v)
        new = Camera(cams[v].K, cams[v].width, cams[v].height, R[i], t[i])
        dr = float(np.degrees(np.arccos(np.clip((np.trace(R[i] @ R0[i].T) - 1) / 2, -1, 1))))
        info["views"][v] = {"rotation_change_deg": round(dr, 4),
                            "centre_change_mm": round(float(1e3 * np.linalg.norm(new.center - C0[i])), 3),
                            "observations": int((ovw == i).sum())}
        out[v] = new
    return (out, info, X) if return_points else (out, info)


def regauge(cams: dict, ref: dict, points: np.ndarray, scale: bool = True,
            rotation: float = 1.0, robust: bool = False) -> tuple:
    """``cams`` moved by the one similarity (rotation, translation, and with ``scale`` a scale
    about the origin) that makes ``points`` (N, 3) m project, over all views, where the ``ref``
    cameras project them (least squares in px). rotation: the fraction α ∈ [0, 1] of the fitted
    rotation ω applied — 1 (True): the full similarity; 0 (False): translation and scale only (the
    bundle's own orientation of the cameras against the mesh is kept); in between: the rotation
    α ω (the orientation that far from the bundle's towards the aligned cameras' mean), with
    translation and scale fitted again under it. robust (with a rotation, ≥ 3 views): the fit is
    repeated without each view in turn; if leaving one out turns the fitted rotation by more than
    :data:`ROBUST_DROP_DEG`, that view's aligned camera is an outlier against the others and the
    bundle, and the similarity is fitted on the other views only (every camera, that one too, is
    still moved by it). A camera the alignment put far off then no longer turns every camera part
    of the way to it; otherwise the result is the plain fit's. info: ``robust_shift_deg`` (per
    view left out) and ``robust_dropped`` (the view, or None).

    The bundle's gauge is the structure's best fit to the start mesh; the refinement, though,
    starts from that mesh as the alignment placed it in each photo (landmarks, silhouettes).
    Re-gauging keeps what the bundle changed between the cameras (their relative poses) and puts
    the head back where the aligned cameras show it, on average over the views. Camera x =
    K (R (s R_S X + t_S) + t) → R' = R R_S, t' = (R t_S + t) / s. Returns (cams, info: the
    similarity applied, the full similarity's rotation ``similarity_rotation_deg`` where one was
    fitted (rotation > 0), and the median px change of ``points`` against ``ref`` before / after).
    """
    from scipy.optimize import least_squares
    views = [v for v in cams if v in ref]
    X = np.asarray(points, np.float64)
    target = {v: ref[v].project(X) for v in views}

    def moved(p):
        RS = _rot(p[:3])
        s = float(np.exp(p[6])) if scale else 1.0
        return {v: Camera(cams[v].K, cams[v].width, cams[v].height, cams[v].R @ RS,
                          (cams[v].R @ p[3:6] + cams[v].t) / s) for v in views}

    def res(p, keep=None):
        m = moved(p)
        return np.concatenate([(m[v].project(X) - target[v]).ravel() for v in (keep or views)])

    alpha = float(rotation)
    if not 0.0 <= alpha <= 1.0:
        raise ValueError(f"regauge(): rotation must be a fraction in [0, 1], got {rotation!r}")
    e0 = np.median(np.linalg.norm(res(np.zeros(7)).reshape(-1, 2), axis=1))

    def fit(free, x0, keep=None):
        def res_free(q):
            p = x0.copy()
            p[free] = q
            return res(p, keep)
        x = x0.copy()
        x[free] = least_squares(res_free, x0[free], x_scale=np.full(len(free), 1e-2), method="lm").x
        return x

    free0 = np.arange(7) if alpha > 0 else np.arange(3, 7)
    x = fit(free0, np.zeros(7))
    extra, keep = {}, None
    if robust and alpha > 0 and len(views) >= 3:
        # leave each view out once: how far does the gauge's rotation move without it?
        shift = {v: float(np.degrees(np.linalg.norm(
            fit(free0, x, [u for u in views if u != v])[:3] - x[:3]))) for v in views}
        worst = max(shift, key=shift.get)
        extra["robust_shift_deg"] = {v: round(d, 3) for v, d in shift.items()}
        extra["robust_dropped"] = worst if shift[worst] > ROBUST_DROP_DEG else None
        if extra["robust_dropped"]:
            keep = [u for u in views if u != worst]
            x = fit(free0, x, keep)
    full = float(np.degrees(np.linalg.norm(x[:3])))
    if 0.0 < alpha < 1.0:
        x = fit(np.arange(3, 7), np.concatenate([alpha * x[:3], x[3:]]), keep)
    out = dict(cams)
    out.update(moved(x))
    e1 = np.median(np.linalg.norm(res(x).reshape(-1, 2), axis=1))
    if alpha > 0:
        extra["similarity_rotation_deg"] = round(full, 4)
    return out, {"rotation_deg": round(float(np.degrees(np.linalg.norm(x[:3]))), 4), **extra,
                 "translation_mm": round(float(1e3 * np.linalg.norm(x[3:6])), 3),
                 "scale": round(float(np.exp(x[6])) if scale else 1.0, 5),
                 "px_to_ref_median": [round(float(e0), 4), round(float(e1), 4)]}


#: ``regauge="auto"``: the rotation (deg) of the full similarity onto the aligned cameras above
#: which the bundle's own orientation is kept instead (translation and scale only). The rotation is
#: the disagreement between the aligned cameras' mean orientation and the orientation the bundle's
#: structure takes against the mesh. Picked on seeds 21–25, 42–51 (cameras only,
#: ``benchmarks/xview_regauge_diag.py``), whose disagreements were 0.28–0.86° or 1.34–2.30°; on
#: seeds 37–41 (0.66–1.85°) there is no such gap. Over all twenty: mean rotation error 0.96°
#: (similarity 1.11°, translation 1.00°, "average" 0.96°); on the fresh seeds 52–56 1.15° (1.21 /
#: 1.00 / 1.03°). Refined meshes did not gain from it (one run each on seeds 46, 47: 0.392 →
#: 0.396, 0.280 → 0.286 mm), so no shipped config uses it; README "Which re-gauge, per capture".
AUTO_REGAUGE_DEG = 1.0
#: The fraction of the similarity's rotation each fixed mode applies (:func:`regauge`).
#: "average": half way between the aligned cameras' mean orientation and the bundle's own, two
#: estimates of the head's orientation with errors of the same size (seeds 21–25, 37–51:
#: median 0.80 / 0.98 / 1.16° front / left 45° / right 45° with the similarity, 0.88 / 0.93 /
#: 1.10° with translation only; README "Which re-gauge, per capture").
REGAUGE_ROTATION = {"similarity": 1.0, "average": 0.5, "translation": 0.0, "robust": 1.0, "icp": 1.0,
                    "icp_average": 1.0}
REGAUGE_MODES = ("similarity", "translation", "average", "auto", "robust", "icp", "icp_average")
#: The fraction of the ICP map each ICP mode applies (:func:`icp_regauge`): "icp_average" goes
#: half-way from the landmark cameras' mean orientation to the structure's fit on the mesh.
ICP_FRACTION = {"icp": 1.0, "icp_average": 0.5}
#: ``regauge="icp"``: the trimmed fraction and the iterations of the ICP of the bundle's
#: structure onto the mesh (:func:`icp_regauge`).
ICP_TRIM, ICP_ITERS = 0.1, 50
#: ``regauge="robust"``: a view whose leaving out turns the similarity's rotation by more than
#: this (deg) is left out of it. On seeds 21–23, 52–54, 57–61 (cameras only,
#: ``benchmarks/xview_regauge_robust_diag.py``) leaving one view out turned it 0.12–2.20°, except
#: seed 54's right45 (aligned 9.2° off): 4.54°. On fresh seeds 62–66 0.15–2.88°: the margin is
#: thin — 2.88° was seed 64's right45, a good view (its left45 was 4.2° off), and leaving it out
#: would have turned the three cameras 3.3 / 2.9 / 3.4° off instead of 0.93 / 1.09 / 0.95°.
ROBUST_DROP_DEG = 3.0


def bundle_cameras(mesh, cams: dict, pairs, regauge_mode: str = "similarity",
                   sigma_px: float = SIGMA_PX, ref: dict | None = None) -> tuple:
    """The refinement's entry: :func:`bundle_adjust` of ``cams`` ({view: Camera} at the size the
    ``pairs`` were computed at; ``pairs`` the :class:`~mitsuface.cross_view.XViewPair` among them,
    e.g. from :func:`mitsuface.refine_run._xview_pairs`) with tracks and the loose gauge, then
    :func:`regauge` onto the input cameras over the pairs' start-surface points x⁰ (every fourth).
    regauge_mode: "similarity" (rotation, translation, scale), "translation" (translation and scale
    only), "average" (half the similarity's rotation, translation and scale), "auto" (the
    similarity unless its rotation exceeds :data:`AUTO_REGAUGE_DEG`, then translation and scale
    only), "robust" (the similarity, fitted without the one view whose aligned camera alone turns
    it by more than :data:`ROBUST_DROP_DEG`, if there is one: :func:`regauge` ``robust``),
    "icp" ("robust", then every camera moved so that the bundle's triangulated structure lies on
    ``mesh``: :func:`icp_regauge`, ``info["regauge"]["icp"]``; with fewer than 100 points it is
    "robust"), "icp_average" (the same with half the ICP map: :data:`ICP_FRACTION`).
    sigma_px: :func:`bundle_adjust`'s reprojection σ (px at the cameras' size); ref: the cameras
    to re-gauge onto (default ``cams``; :func:`mitsuface.refine_run.settle_cameras` keeps its
    first round's input there for "icp_average", so that the rounds do not compound the move).
    Returns ``({view: Camera}, info)``; ``info["regauge"]`` carries
    the re-gauge used (``mode``; with "auto" also the full similarity's rotation,
    ``similarity_rotation_deg``: :func:`regauge_auto`)."""
    from mitsuface.project_photons import _interp
    if regauge_mode not in REGAUGE_MODES:
        raise ValueError(f"bundle_cameras(): regauge_mode must be one of {', '.join(REGAUGE_MODES)}, "
                         f"got {regauge_mode!r}")
    adjusted, info, structure = bundle_adjust(cams, pairs, mesh, sigma_px=sigma_px, return_points=True)
    pts = [_interp(mesh.vertices.astype(np.float64), mesh, p.samples.face, p.samples.bary)
           for p in pairs if len(p.samples.face)]
    if not pts or not info.get("views"):
        return dict(cams), {**info, "regauge": None}
    if info["points"] < MIN_POINTS:   # too few to place any camera (or to fit the re-gauge)
        return dict(cams), {**info, "regauge": None, "views": {},
                            "skipped": f"{info['points']} points (< {MIN_POINTS}): cameras kept"}
    X = np.concatenate(pts)[::4]
    ref = cams if ref is None else ref
    if regauge_mode == "auto":
        out, rg = regauge_auto(adjusted, ref, X)
    else:
        out, rg = regauge(adjusted, ref, X, rotation=REGAUGE_ROTATION[regauge_mode],
                          robust=regauge_mode in ("robust", "icp", "icp_average"))
        rg["mode"] = regauge_mode
        if regauge_mode in ICP_FRACTION and len(structure) >= 100:
            Y = structure_moved(adjusted, out, structure, rg["scale"])
            out, rg["icp"] = icp_regauge(out, mesh, Y, fraction=ICP_FRACTION[regauge_mode])
    return out, {**info, "regauge": rg}


def structure_moved(cams_from: dict, cams_to: dict, X: np.ndarray, scale: float) -> np.ndarray:
    """The structure X (P, 3) m of the frame of ``cams_from`` in that of ``cams_to``, which is
    cams_from moved by one similarity of scale ``scale`` (:func:`regauge`): through any one
    camera c, R_to Y + t_to = (R_from X + t_from) / scale (every camera gives the same Y)."""
    v = next(iter(cams_to))
    a, b = cams_from[v], cams_to[v]
    xc = (np.asarray(X, np.float64) @ a.R.T + a.t) / scale
    return (xc - b.t) @ b.R


def icp_regauge(cams: dict, mesh, structure: np.ndarray, trim: float = ICP_TRIM,
                iters: int = ICP_ITERS, fraction: float = 1.0) -> tuple:
    """``cams`` moved by the rigid map that lays the bundle's ``structure`` (P, 3) m (points in
    their frame, triangulated from two or three photos) onto ``mesh`` by point-to-plane ICP
    (:func:`mitsuface.evaluate.icp`, closest points, the worst ``trim`` fraction dropped): the
    head is then placed against the cameras where its surface best fits the surface the photos
    triangulate, as the evaluation places it against the truth, instead of where the landmark
    cameras put it on average (:func:`regauge`). A camera that saw a structure point Y sees the
    moved point Y' = R_I Y + t_I at the same pixel: R_c' = R_c R_Iᵀ, t_c' = t_c − R_c R_Iᵀ t_I.
    fraction ∈ [0, 1]: that part of the map (rotation f·ω about the structure's centroid c, c
    moved by f of its full displacement): 0.5 puts the cameras half-way between the input ones
    and the ICP fit, two estimates of the head's place whose errors are largely independent.
    Returns ``(cams, info)``: info = {"rotation_deg", "shift_mm" (the full map's), "points",
    "fraction"}."""
    from scipy.spatial.transform import Rotation
    from mitsuface.evaluate import gauge_camera, icp
    if not 0.0 <= fraction <= 1.0:
        raise ValueError(f"icp_regauge(): fraction must be in [0, 1], got {fraction!r}")
    R, t = icp(mesh.vertices.astype(np.float64), mesh.faces, structure, iters=iters, trim=trim)
    Ri, ti = R.T, -R.T @ t        # structure → mesh frame
    if fraction < 1.0:
        cen = np.asarray(structure, np.float64).mean(0)
        Rf = Rotation.from_rotvec(Rotation.from_matrix(Ri).as_rotvec() * fraction).as_matrix()
        ti = cen + fraction * (Ri @ cen + ti - cen) - Rf @ cen
        Ri = Rf
    ang = float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1.0, 1.0))))
    return ({v: gauge_camera(c, Ri, ti) for v, c in cams.items()},
            {"rotation_deg": round(ang, 4), "shift_mm": round(float(np.linalg.norm(t)) * 1e3, 3),
             "points": int(len(structure)), "fraction": fraction})


def regauge_auto(cams: dict, ref: dict, points: np.ndarray,
                 limit_deg: float = AUTO_REGAUGE_DEG) -> tuple:
    """:func:`regauge` with the rotation where the full similarity turns the cameras by at most
    ``limit_deg`` (the aligned cameras and the bundle agree: their mean orientation is kept),
    translation and scale only where it turns them further (the bundle's own orientation against
    the mesh is kept). Returns ``(cams, info)``: :func:`regauge`'s info with ``mode``
    ("similarity" / "translation") and ``similarity_rotation_deg``."""
    out, rg = regauge(cams, ref, points)
    turn = rg["similarity_rotation_deg"]
    mode = "translation" if turn > limit_deg else "similarity"
    if mode == "translation":
        out, rg = regauge(cams, ref, points, rotation=False)
    return out, {**rg, "mode": mode, "similarity_rotation_deg": turn}
