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
  (what "the cameras in the fitted head's frame" means), without bending individual points;
- camera prior: ω / σ_ω and τ / σ_τ, very weak (keeps a view with few correspondences in place).

Solved by Levenberg–Marquardt with the points eliminated (each point's 3 × 3 block; the reduced
system has 6 unknowns per view), Huber weights on the reprojections. Units: px at the pair's camera size, metres, radians.
"""
from __future__ import annotations

import numpy as np

from mitsuface.camera import Camera

#: Reprojection σ (px at 512 px), gauge σ (m), camera prior σ (rad, m); most points per pair.
SIGMA_PX, SIGMA_MESH_M, SIGMA_OMEGA, SIGMA_TAU_M = 1.0, 5e-3, np.radians(5.0), 0.02
MAX_POINTS = 4000


def _rot(w: np.ndarray) -> np.ndarray:
    """(..., 3) rotation vectors → (..., 3, 3) matrices (Rodrigues)."""
    w = np.asarray(w, np.float64)
    th = np.linalg.norm(w, axis=-1)[..., None, None]
    k = w / np.maximum(th[..., 0], 1e-300)
    K = np.zeros(w.shape[:-1] + (3, 3))
    K[..., 0, 1], K[..., 0, 2], K[..., 1, 2] = -k[..., 2], k[..., 1], -k[..., 0]
    K[..., 1, 0], K[..., 2, 0], K[..., 2, 1] = k[..., 2], -k[..., 1], k[..., 0]
    s, c = np.sin(th), np.cos(th)
    return np.eye(3) + s * K + (1 - c) * (K @ K)


def corrected(cam: Camera, q: np.ndarray) -> Camera:
    """``cam`` with the correction q = (ω, τ) (6,): R' = ΔR(ω) R, t' = ΔR(ω) t + τ."""
    dR = _rot(np.asarray(q[:3], np.float64))
    return Camera(cam.K, cam.width, cam.height, dR @ cam.R, dR @ cam.t + np.asarray(q[3:], np.float64))


def _project(R, t, K, X):
    """Pinhole projection of (N, 3) points with per-point (N, 3, 3) R, (N, 3) t, (N, 3, 3) K."""
    xc = np.einsum("nij,nj->ni", R, X) + t
    z = np.where(np.abs(xc[:, 2]) < 1e-9, 1e-9, xc[:, 2])
    return np.stack([K[:, 0, 0] * xc[:, 0] / z + K[:, 0, 2], K[:, 1, 1] * xc[:, 1] / z + K[:, 1, 2]], 1)


def _skew(v: np.ndarray) -> np.ndarray:
    """(N, 3) → (N, 3, 3) cross-product matrices [v]×."""
    S = np.zeros(v.shape[:-1] + (3, 3))
    S[..., 0, 1], S[..., 0, 2], S[..., 1, 2] = -v[..., 2], v[..., 1], -v[..., 0]
    S[..., 1, 0], S[..., 2, 0], S[..., 2, 1] = v[..., 2], -v[..., 1], v[..., 0]
    return S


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


def bundle_adjust(cams: dict, pairs, mesh, fixed=(), sigma_px: float = SIGMA_PX,
                  sigma_mesh_m: float = SIGMA_MESH_M, max_points: int = MAX_POINTS,
                  seed: int = 0, iters: int = 30, huber: float = 1.0) -> tuple:
    """Cameras re-solved on the L_xview correspondences (module docstring).

    cams: {view: :class:`Camera`} at the size the pairs were computed at; pairs: iterable of
    :class:`mitsuface.cross_view.XViewPair` (src j, dst k, samples of the mesh seen in k,
    target_j (J, 2) px in j, target_k (J, 2) px in k, points (J, 3) m triangulated, normals);
    mesh: the current :class:`Mesh` (the gauge); fixed: views whose camera stays as given (with
    none fixed the mesh prior sets the gauge); max_points: at most this many correspondences per
    pair (a seeded random subset); iters: Levenberg–Marquardt steps (Gauss–Newton on the
    cameras with the points eliminated by their 3 × 3 blocks, Huber weights at ``huber`` σ).
    Returns ``(cams, info)``: the new cameras (same sizes) and per view the rotation (deg) and
    centre (mm) change, with the residual statistics before and after.
    """
    from mitsuface.project_photons import _interp
    views = sorted(cams)
    free = [v for v in views if v not in set(fixed)]
    rng = np.random.default_rng(seed)
    A, B, UA, UB, X0, XS, N = [], [], [], [], [], [], []
    for p in pairs:
        if p.src not in cams or p.dst not in cams or not len(p.points):
            continue
        J = len(p.points)
        sel = np.sort(rng.choice(J, max_points, replace=False)) if J > max_points else np.arange(J)
        A += [views.index(p.src)] * len(sel)
        B += [views.index(p.dst)] * len(sel)
        UA.append(p.target_j[sel])
        UB.append(p.target_k[sel])
        XS.append(_interp(mesh.vertices.astype(np.float64), mesh, p.samples.face[sel],
                          p.samples.bary[sel]))
        X0.append(p.points[sel])
        N.append(p.normals[sel])
    n = len(A)
    if n == 0 or not free:
        return dict(cams), {"points": n, "views": {}}
    UA, UB, X, XS, N = (np.concatenate(x).astype(np.float64) for x in (UA, UB, X0, XS, N))
    va, vb = np.array(A), np.array(B)
    V = len(views)
    R = np.stack([cams[v].R for v in views])
    t = np.stack([cams[v].t for v in views])
    Kv = np.stack([cams[v].K for v in views])
    R0, C0 = R.copy(), np.stack([cams[v].center for v in views])
    isfree = np.array([v in free for v in views])
    q = np.zeros((V, 6))  # accumulated corrections (small-angle sum), for the camera prior
    prior_w = np.array([1 / SIGMA_OMEGA ** 2] * 3 + [1 / SIGMA_TAU_M ** 2] * 3)

    def residuals(R, t, X):
        ra, Ja, Pa = _obs_jacobians(R[va], t[va], Kv[va], X, UA)
        rb, Jb, Pb = _obs_jacobians(R[vb], t[vb], Kv[vb], X, UB)
        rm = ((X - XS) * N).sum(1)
        return ra, Ja, Pa, rb, Jb, Pb, rm

    def weights(r):
        e = np.linalg.norm(r, axis=1) / sigma_px
        return np.where(e <= huber, 1.0, huber / np.maximum(e, 1e-12)) / sigma_px ** 2

    def cost(ra, rb, rm, q):
        def h(r):
            e = np.linalg.norm(r, axis=1) / sigma_px
            return np.where(e <= huber, 0.5 * e ** 2, huber * e - 0.5 * huber ** 2).sum()
        return h(ra) + h(rb) + 0.5 * (rm ** 2).sum() / sigma_mesh_m ** 2 + \
            0.5 * (q[isfree] ** 2 * prior_w).sum()

    res = residuals(R, t, X)
    c = cost(res[0], res[3], res[6], q)
    rep0 = np.concatenate([np.linalg.norm(res[0], axis=1), np.linalg.norm(res[3], axis=1)])
    lam, steps = 1e-3, 0
    for _ in range(iters):
        ra, Ja, Pa, rb, Jb, Pb, rm = res
        wa, wb = weights(ra), weights(rb)
        wm = 1.0 / sigma_mesh_m ** 2
        # point blocks H_pp (N, 3, 3), g_p (N, 3); camera–point blocks H_cp per observation
        Hpp = np.einsum("nki,nkj->nij", Pa, Pa) * wa[:, None, None] + \
            np.einsum("nki,nkj->nij", Pb, Pb) * wb[:, None, None] + wm * N[:, :, None] * N[:, None, :]
        gp = np.einsum("nki,nk->ni", Pa, ra) * wa[:, None] + np.einsum("nki,nk->ni", Pb, rb) * wb[:, None] + \
            wm * N * rm[:, None]
        Hpp = Hpp + lam * np.eye(3) * np.trace(Hpp, axis1=1, axis2=2)[:, None, None] / 3
        Hinv = np.linalg.inv(Hpp)
        Hcc = np.zeros((V * 6, V * 6))
        gc = np.zeros(V * 6)
        Ma = np.einsum("nki,nkj->nij", Ja, Pa) * wa[:, None, None]  # (N, 6, 3) H_cp of view a
        Mb = np.einsum("nki,nkj->nij", Jb, Pb) * wb[:, None, None]
        Haa = np.einsum("nki,nkj->nij", Ja, Ja) * wa[:, None, None]
        Hbb = np.einsum("nki,nkj->nij", Jb, Jb) * wb[:, None, None]
        ga = np.einsum("nki,nk->ni", Ja, ra) * wa[:, None]
        gb = np.einsum("nki,nk->ni", Jb, rb) * wb[:, None]
        MaH, MbH = Ma @ Hinv, Mb @ Hinv
        for vi in range(V):
            sa, sb = va == vi, vb == vi
            Hcc[6 * vi:6 * vi + 6, 6 * vi:6 * vi + 6] += Haa[sa].sum(0) + Hbb[sb].sum(0) \
                - np.einsum("nij,nkj->ik", MaH[sa], Ma[sa]) - np.einsum("nij,nkj->ik", MbH[sb], Mb[sb])
            gc[6 * vi:6 * vi + 6] += ga[sa].sum(0) + gb[sb].sum(0) \
                - np.einsum("nij,nj->i", MaH[sa], gp[sa]) - np.einsum("nij,nj->i", MbH[sb], gp[sb])
            for vj in range(V):
                s_ab = sa & (vb == vj)
                if s_ab.any():
                    blk = -np.einsum("nij,nkj->ik", MaH[s_ab], Mb[s_ab])
                    Hcc[6 * vi:6 * vi + 6, 6 * vj:6 * vj + 6] += blk
                    Hcc[6 * vj:6 * vj + 6, 6 * vi:6 * vi + 6] += blk.T
        Hcc += np.diag(np.tile(prior_w, V))
        gc += (q * prior_w).ravel()
        Hcc += lam * np.diag(np.diag(Hcc))
        keep = np.repeat(isfree, 6)
        dc = np.zeros(V * 6)
        dc[keep] = np.linalg.solve(Hcc[np.ix_(keep, keep)], -gc[keep])
        d = dc.reshape(V, 6)
        dX = -np.einsum("nij,nj->ni", Hinv, gp + np.einsum("nji,nj->ni", Ma, d[va])
                        + np.einsum("nji,nj->ni", Mb, d[vb]))
        dR = _rot(d[:, :3])
        R1 = dR @ R
        t1 = np.einsum("vij,vj->vi", dR, t) + d[:, 3:]
        res1 = residuals(R1, t1, X + dX)
        c1 = cost(res1[0], res1[3], res1[6], q + d)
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
    ra, rb, rm = res[0], res[3], res[6]
    rep1 = np.concatenate([np.linalg.norm(ra, axis=1), np.linalg.norm(rb, axis=1)])
    out, info = dict(cams), {"points": n, "steps": steps, "views": {}}
    info["reprojection_median_px"] = [round(float(np.median(rep0)), 4), round(float(np.median(rep1)), 4)]
    info["point_to_mesh_median_mm"] = round(float(1e3 * np.median(np.abs(rm))), 4)
    for v in free:
        i = views.index(v)
        new = Camera(cams[v].K, cams[v].width, cams[v].height, R[i], t[i])
        dr = float(np.degrees(np.arccos(np.clip((np.trace(R[i] @ R0[i].T) - 1) / 2, -1, 1))))
        info["views"][v] = {"rotation_change_deg": round(dr, 4),
                            "centre_change_mm": round(float(1e3 * np.linalg.norm(new.center - C0[i])), 3),
                            "points": int(((va == i) | (vb == i)).sum())}
        out[v] = new
    return out, info
