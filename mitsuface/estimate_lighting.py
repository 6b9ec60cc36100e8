"""SH lighting estimation with geometry, texture and pose fixed (§4.1, L_light).

    L_light(L) = Σ_views Σ_{i ∉ B} (Ψ(v, T, R_yaw L, T_cam)_i − I_i)²

over the non-background pixels of every view, with Ψ the Mitsuba render (``prb``, max_depth 3:
direct light plus two bounces, the same light transport as the forward render
:func:`mitsuface.render.render`), ``v`` the mesh, ``T`` the albedo, ``T_cam`` the camera and
``L`` the **world-frame** order-2 SH lighting (9, 3). The light is static while the head turns, so
view ``j`` (head yaw ψ_j) sees the head-frame coefficients ``R(G_j) L`` with ``G_j = R_y(-ψ_j)``
(:func:`mitsuface.synth.rotate_environment_yaw`) and ``R`` the exact 9×9 SH rotation
(:func:`mitsuface.sh.sh_rotation`): the only free parameters are the 27 world coefficients.

Two estimators, composed by :func:`estimate_sh`:

* :func:`estimate_sh_linear` — the render is linear in the envmap radiance, so we render, per
  view, the 9 basis images Ψ_k (envmap = Y_k in all channels, as ``max(Y_k, 0)`` minus
  ``max(-Y_k, 0)`` because Mitsuba envmaps must be non-negative; the emitter interpolates
  texels linearly, so the difference is exactly the render of Y_k) and solve the per-channel
  linear least squares for L exactly.
* :func:`estimate_sh_ad` — Adam (``mi.ad.Adam``) on the 27 world coefficients through Mitsuba
  AD (``prb``), the envmap written by the :class:`MfSHEnvmap` (``plugins/mf_sh_envmap.py``) adapter.

Clamping: true radiance is non-negative but an order-2 SH fit may dip below zero, and the
forward render clamps the SH radiance at zero (:func:`mitsuface.sh.clamp_radiance`). The linear
solve models the *unclamped* SH render (exact where L ≥ 0 everywhere); the AD refinement renders
through the same clamp as the forward render, so :func:`estimate_sh` (linear warm start, then AD)
fits exactly the model used to render an estimate. Coefficients are returned unclamped.
"""
from __future__ import annotations

import time

import numpy as np

from mitsuface.backend import mitsuba
from mitsuface.camera import Camera
from mitsuface.scene import SCENE_DIR, SH_ENVMAP_HEIGHT, build_head_scene, make_integrator
from mitsuface.sh import N_COEFFS, sh_rotation
from mitsuface.types import LightingSH, Mesh

#: integrator and depth of every render here (prb: fast adjoint; ``direct`` is ~20× slower).
INTEGRATOR, MAX_DEPTH = "prb", 3
#: Y_0 = 1 / (2 √π): radiance of a constant environment g is c_0 = g / Y_0.
_Y0 = 0.28209479177387814


def head_rotation(head_yaw_deg: float) -> np.ndarray:
    """(9, 9) rotation taking world SH coefficients to the head frame of a head yawed by ψ.

    Head → world is ``G = R_y(-ψ)``, head-frame radiance ``L_h(ω) = L_w(G ω)`` (as in
    :func:`mitsuface.synth.rotate_environment_yaw`), so ``c_head = sh_rotation(G) @ c_world``.
    """
    a = np.radians(-float(head_yaw_deg))
    G = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    return sh_rotation(G)


def ambient_sh(radiance) -> LightingSH:
    """Constant environment of ``radiance`` (scalar or (3,) RGB) as SH."""
    c = np.zeros((N_COEFFS, 3), np.float32)
    c[0] = np.broadcast_to(np.asarray(radiance, np.float64), (3,)) / _Y0
    return LightingSH(c)


def masked_psnr(estimate: np.ndarray, truth: np.ndarray, mask: np.ndarray) -> float:
    """PSNR (dB) of two (H, W, 3) linear images over ``mask`` (H, W), peak = max truth there."""
    m = np.asarray(mask, bool)
    mse = float(((estimate[m] - truth[m]) ** 2).mean())
    peak = float(truth[m].max())
    return float("inf") if mse == 0 else 10.0 * np.log10(peak * peak / mse)


def _check_views(views, who: str):
    if not views:
        raise ValueError(f"{who}: expected at least one (photo, mask, camera, head_yaw_deg) view")
    out = []
    for j, v in enumerate(views):
        if len(v) != 4:
            raise ValueError(f"{who}: view {j}: expected (photo, mask, camera, head_yaw_deg), got {len(v)} items")
        photo, mask, cam, yaw = v
        photo, mask = np.asarray(photo), np.asarray(mask)
        if not isinstance(cam, Camera):
            raise TypeError(f"{who}: view {j}: expected a Camera, got {type(cam).__name__}")
        if photo.shape != (cam.height, cam.width, 3):
            raise ValueError(f"{who}: view {j}: expected a ({cam.height}, {cam.width}, 3) linear photo, "
                             f"got {photo.shape}")
        if mask.shape != (cam.height, cam.width):
            raise ValueError(f"{who}: view {j}: expected a ({cam.height}, {cam.width}) bool mask, got {mask.shape}")
        if not mask.any():
            raise ValueError(f"{who}: view {j}: mask has no foreground pixel")
        if not np.all(np.isfinite(photo)):
            raise ValueError(f"{who}: view {j}: photo contains NaN or Inf")
        out.append((photo.astype(np.float32), mask.astype(bool), cam, float(yaw)))
    return out


def _sh_envmap_adapter():
    """``plugins/mf_sh_envmap.py``'s :class:`MfSHEnvmap` (``plugins/`` is not a package)."""
    import importlib.util
    import sys
    if "mf_sh_envmap" not in sys.modules:
        path = SCENE_DIR.parent / "plugins" / "mf_sh_envmap.py"
        spec = importlib.util.spec_from_file_location("mf_sh_envmap", path)
        mod = importlib.util.module_from_spec(spec)
        sys.modules["mf_sh_envmap"] = mod
        spec.loader.exec_module(mod)
    return sys.modules["mf_sh_envmap"].MfSHEnvmap


def _view_scenes(views, mesh: Mesh, albedo, spp: int):
    """One head scene per view (its own sensor and envmap), and its parameters."""
    mi = mitsuba()
    scenes = [build_head_scene(mesh, albedo, cam, ambient_sh(1.0), spp=spp, max_depth=MAX_DEPTH)
              for _, _, cam, _ in views]
    return scenes, [mi.traverse(s) for s in scenes]


# ------------------------------------------------------------------------------ linear
def basis_images(mesh: Mesh, albedo, camera: Camera, spp: int = 64, seed: int = 0) -> np.ndarray:
    """(9, H, W, 3) float32: Ψ_k, the render under the envmap ``Y_k`` (head frame) in all channels.

    Each is ``render(max(Y_k, 0)) − render(max(−Y_k, 0))`` (Y_0 > 0 needs one render).
    """
    views = [(np.zeros((camera.height, camera.width, 3)), np.ones((camera.height, camera.width), bool),
              camera, 0.0)]
    return _basis_images(*_view_scenes(views, mesh, albedo, spp), spp, seed)[0]


def _basis_images(scenes, params, spp: int, seed: int):
    MfSHEnvmap = _sh_envmap_adapter()
    mi = mitsuba()
    integ = make_integrator(INTEGRATOR, MAX_DEPTH)
    out = []
    for scene, p in zip(scenes, params):
        imgs = []
        for k in range(N_COEFFS):
            img = 0.0
            for sign in ((1.0,) if k == 0 else (1.0, -1.0)):
                c = np.zeros((N_COEFFS, 3), np.float32)
                c[k] = sign
                MfSHEnvmap(c, SH_ENVMAP_HEIGHT).write(p)
                img = img + sign * np.array(mi.render(scene, seed=seed + k, spp=spp, integrator=integ))[..., :3]
            imgs.append(img)
        out.append(np.stack(imgs).astype(np.float32))
    return out


def estimate_sh_linear(views, mesh: Mesh, albedo: np.ndarray, spp: int = 64, seed: int = 0) -> LightingSH:
    """World SH (9, 3) minimising L_light for the *unclamped* SH render, by exact least squares.

    views:  list of ``(photo, mask, camera, head_yaw_deg)``: photo (H, W, 3) float32 linear RGB,
            mask (H, W) bool non-background, :class:`Camera` in the head frame, yaw in degrees.
    mesh:   :class:`Mesh` in the head frame (metres); albedo (H, W, 3) float32 linear RGB.
    spp:    samples per pixel of each basis render (17 renders per view).
    """
    views = _check_views(views, "estimate_sh_linear()")
    scenes, params = _view_scenes(views, mesh, albedo, spp)
    psi = _basis_images(scenes, params, spp, seed)
    return LightingSH(_solve_linear(views, psi).astype(np.float32))


def _solve_linear(views, psi) -> np.ndarray:
    """Per channel: rows = masked pixels of all views, column j = Σ_k R_view[k, j] Ψ_k."""
    coeffs = np.zeros((N_COEFFS, 3))
    for ch in range(3):
        A, b = [], []
        for (photo, mask, _, yaw), P in zip(views, psi):
            R = head_rotation(yaw)
            A.append(np.einsum("kn,kj->nj", P[:, mask, ch].astype(np.float64), R))
            b.append(photo[mask, ch].astype(np.float64))
        coeffs[:, ch] = np.linalg.lstsq(np.concatenate(A), np.concatenate(b), rcond=None)[0]
    return coeffs


# ------------------------------------------------------------------------------ AD
def _rotate_dr(coeffs, R: np.ndarray):
    """``R @ coeffs`` for a (9, 3) ``mi.TensorXf`` (differentiable; R a constant (9, 9))."""
    mi = mitsuba()
    import drjit as dr
    ch = dr.arange(mi.UInt32, 3 * N_COEFFS) % 3
    out = dr.zeros(mi.Float, 3 * N_COEFFS)
    for j in range(N_COEFFS):
        if np.any(R[:, j]):
            out += mi.Float(np.repeat(R[:, j], 3).astype(np.float32)) * dr.gather(mi.Float, coeffs.array, j * 3 + ch)
    return mi.TensorXf(out, (N_COEFFS, 3))


def estimate_sh_ad(views, mesh: Mesh, albedo: np.ndarray, init: LightingSH | None = None,
                   iters: int = 60, lr: float = 0.02, spp: int = 4, seed: int = 0,
                   stats: dict | None = None) -> LightingSH:
    """World SH (9, 3) minimising L_light (clamped SH render) by Adam through Mitsuba AD (prb).

    views, mesh, albedo: as :func:`estimate_sh_linear`. init: start (default: ambient grey of the
    mean photo brightness / mean albedo). Each iteration renders every view at ``spp`` with a new
    seed, back-propagates the mean squared masked error of all views into the 27 world
    coefficients and takes one Adam step (learning rate ``lr``, halved over the last third).
    ``stats`` (optional dict) receives ``seconds_per_iter`` and the ``loss`` history.
    """
    MfSHEnvmap = _sh_envmap_adapter()
    mi = mitsuba()
    import drjit as dr
    views = _check_views(views, "estimate_sh_ad()")
    if init is None:
        a = float(np.asarray(albedo, np.float64).mean())
        init = ambient_sh(np.mean([p[m].mean() for p, m, _, _ in views]) / max(a, 1e-3))
    scenes, params = _view_scenes(views, mesh, albedo, spp)
    integ = make_integrator(INTEGRATOR, MAX_DEPTH)
    lights = [MfSHEnvmap(init.coeffs, SH_ENVMAP_HEIGHT) for _ in views]
    rots = [head_rotation(yaw) for _, _, _, yaw in views]
    refs = [mi.TensorXf(p) for p, _, _, _ in views]
    n_px = sum(int(m.sum()) for _, m, _, _ in views)
    w = [mi.TensorXf(np.repeat(m[..., None], 3, 2).astype(np.float32) / n_px) for _, m, _, _ in views]
    opt = mi.ad.Adam(lr=lr)
    opt["coeffs"] = mi.TensorXf(np.asarray(init.coeffs, np.float32))
    losses, t0 = [], time.perf_counter()
    for it in range(iters):
        if it == (2 * iters) // 3:
            opt.set_learning_rate(lr / 2)
        total = 0.0
        for j, (scene, p) in enumerate(zip(scenes, params)):
            lights[j].coeffs = _rotate_dr(opt["coeffs"], rots[j])
            lights[j].write(p)
            img = mi.render(scene, p, seed=seed + it * len(views) + j, spp=spp, integrator=integ)
            loss = dr.sum(w[j] * dr.square(img - refs[j]), axis=None)
            dr.backward(loss)
            total += float(loss.array[0] if hasattr(loss, "array") else loss)
        opt.step()
        losses.append(total)
    if stats is not None:
        stats.update(seconds_per_iter=(time.perf_counter() - t0) / max(iters, 1), loss=losses)
    return LightingSH(np.array(opt["coeffs"], np.float32).reshape(N_COEFFS, 3))


def estimate_sh(views, mesh: Mesh, albedo: np.ndarray, iters: int = 30, lr: float = 0.01,
                spp: int = 4, basis_spp: int = 64, seed: int = 0) -> LightingSH:
    """World-frame SH lighting (9, 3) for fixed geometry, texture and poses (§4.1, L_light).

    Exact linear least squares (:func:`estimate_sh_linear`, ``basis_spp``) as the warm start,
    then ``iters`` Adam steps of :func:`estimate_sh_ad` (``spp``, ``lr``) through the clamped
    render; ``iters=0`` returns the linear solution.
    """
    warm = estimate_sh_linear(views, mesh, albedo, spp=basis_spp, seed=seed)
    if iters <= 0:
        return warm
    return estimate_sh_ad(views, mesh, albedo, init=warm, iters=iters, lr=lr, spp=spp, seed=seed + 7919)
