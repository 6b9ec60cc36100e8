"""Order-2 real spherical harmonics for environment lighting (9 coefficients per colour).

Ordering and normalisation are those of Dr.Jit's ``dr.sh_eval`` (orthonormal on the sphere,
Condon–Shortley phase), index ``k = l(l+1) + m``:

    Y_0 = 0.282095                       Y_4 =  1.092548 x y
    Y_1 = -0.488603 y                    Y_5 = -1.092548 y z
    Y_2 =  0.488603 z                    Y_6 =  0.315392 (3 z² - 1)
    Y_3 = -0.488603 x                    Y_7 = -1.092548 x z
                                         Y_8 =  0.546274 (x² - y²)

Radiance in world direction ω (unit, world frame of :mod:`mitsuface.types`: +Y up, face +Z):
``L(ω) = Σ_k c_k Y_k(ω)`` with ``c`` (9, 3) linear RGB. Environment maps use Mitsuba's
lat-long mapping (:mod:`mitsuface.envmap`).

Projection (``envmap_to_sh``) is the solid-angle-weighted least-squares fit
``c = (Bᵀ W B)⁻¹ Bᵀ W L`` with W the pixel solid angles; with an exact quadrature Bᵀ W B = I
and this is the plain projection ``c_k = ∫ L Y_k dω``; the Gram correction removes the
quadrature error of the finite grid, so SH → envmap → SH is exact up to float rounding.
"""
from __future__ import annotations

import numpy as np

from mitsuface.envmap import check_envmap, envmap_directions, envmap_solid_angles

N_COEFFS = 9
_C0, _C1, _C2, _C3, _C4 = 0.28209479177387814, 0.4886025119029199, 1.0925484305920792, 0.31539156525252005, 0.5462742152960396


def check_coeffs(coeffs, who: str) -> np.ndarray:
    c = np.asarray(coeffs, np.float64)
    if c.shape != (N_COEFFS, 3):
        raise ValueError(f"{who}: expected (9, 3) SH coefficients, got {c.shape}")
    if not np.all(np.isfinite(c)):
        raise ValueError(f"{who}: SH coefficients contain NaN or Inf")
    return c


def sh_basis(dirs: np.ndarray) -> np.ndarray:
    """Real SH basis, order 2: dirs (N, 3) world directions (normalised here) → (N, 9) float64."""
    d = np.asarray(dirs, np.float64)
    if d.ndim != 2 or d.shape[1] != 3:
        raise ValueError(f"sh_basis(): expected (N, 3) directions, got {d.shape}")
    n = np.linalg.norm(d, axis=1, keepdims=True)
    if np.any(n == 0):
        raise ValueError("sh_basis(): zero-length direction")
    x, y, z = (d / n).T
    return np.stack([
        np.full_like(x, _C0), -_C1 * y, _C1 * z, -_C1 * x,
        _C2 * x * y, -_C2 * y * z, _C3 * (3 * z * z - 1), -_C2 * x * z, _C4 * (x * x - y * y),
    ], axis=1)


def sh_eval(coeffs: np.ndarray, dirs: np.ndarray) -> np.ndarray:
    """Radiance L(ω) (N, 3) of SH coeffs (9, 3) in directions (N, 3)."""
    return sh_basis(dirs) @ check_coeffs(coeffs, "sh_eval()")


#: Clamped-cosine convolution of order-2 SH per band l (Ramamoorthi & Hanrahan): π, 2π/3, π/4.
_IRRADIANCE_BAND = np.array([np.pi] + [2 * np.pi / 3] * 3 + [np.pi / 4] * 5)


def sh_irradiance(coeffs: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """Diffuse irradiance E(n) = Σ Â_l c_lm Y_lm(n) (N, 3) of SH radiance coeffs (9, 3) at unit
    normals (N, 3) (no shadowing; a white diffuse surface has radiance E / π)."""
    return (sh_basis(normals) * _IRRADIANCE_BAND) @ check_coeffs(coeffs, "sh_irradiance()")


def sh_to_envmap(coeffs: np.ndarray, height: int = 64) -> np.ndarray:
    """SH coeffs (9, 3) → lat-long envmap (H, 2H, 3) float32, Mitsuba orientation, unclamped.

    SH radiance may dip below zero; renderers should clamp (:func:`clamp_radiance`).
    """
    c = check_coeffs(coeffs, "sh_to_envmap()")
    d = envmap_directions(height).reshape(-1, 3)
    return (sh_basis(d) @ c).reshape(height, 2 * height, 3).astype(np.float32)


def clamp_radiance(env: np.ndarray) -> np.ndarray:
    """Radiance is non-negative: max(env, 0) (also keeps Mitsuba's sampling warp valid)."""
    return np.maximum(env, 0.0).astype(np.float32)


def envmap_to_sh(env: np.ndarray) -> np.ndarray:
    """Lat-long envmap (H, W, 3) linear RGB (Mitsuba orientation) → SH coeffs (9, 3) float32."""
    env = check_envmap(env, "envmap_to_sh()").astype(np.float64)
    h, w = env.shape[:2]
    B = sh_basis(envmap_directions(h, w).reshape(-1, 3))
    W = envmap_solid_angles(h, w).reshape(-1, 1)
    gram = B.T @ (W * B)
    return np.linalg.solve(gram, B.T @ (W * env.reshape(-1, 3))).astype(np.float32)


def sh_to_envmap_dr(coeffs, height: int = 64):
    """Differentiable :func:`sh_to_envmap`: ``mi.TensorXf`` (9, 3) → ``mi.TensorXf`` (H, 2H, 3).

    The basis is a constant; the result is linear in ``coeffs`` so gradients flow back to them.
    """
    from mitsuface.backend import mitsuba
    mi = mitsuba()
    import drjit as dr

    if tuple(coeffs.shape) != (N_COEFFS, 3):
        raise ValueError(f"sh_to_envmap_dr(): expected (9, 3) coefficients, got {tuple(coeffs.shape)}")
    B = sh_basis(envmap_directions(height).reshape(-1, 3)).astype(np.float32)  # (N, 9)
    n = B.shape[0]
    channel = dr.arange(mi.UInt32, 3 * n) % 3
    out = dr.zeros(mi.Float, 3 * n)
    for k in range(N_COEFFS):
        bk = mi.Float(np.repeat(B[:, k], 3))
        out += bk * dr.gather(mi.Float, coeffs.array, k * 3 + channel)
    return mi.TensorXf(out, (height, 2 * height, 3))


def sh_rotation(G: np.ndarray) -> np.ndarray:
    """(9, 9) float64 matrix ``R`` rotating SH coefficients: if ``f(ω) = Y(ω)·c`` then
    ``g(ω) = f(G ω) = Y(ω)·(R c)`` exactly, for a 3×3 rotation ``G``.

    Derived numerically: order-2 SH are closed under rotation, so ``Y(G ω) = Y(ω) R`` holds for
    every ω and ``R`` is the least-squares solution over many (Fibonacci-sphere) directions
    (exact to float rounding). Block-diagonal: l = 0 (1×1), l = 1 (3×3), l = 2 (5×5).
    """
    G = np.asarray(G, np.float64)
    if G.shape != (3, 3) or not np.allclose(G @ G.T, np.eye(3), atol=1e-6):
        raise ValueError(f"sh_rotation(): expected a 3x3 rotation matrix, got shape {G.shape}")
    n = 256
    i = np.arange(n) + 0.5
    z = 1 - 2 * i / n
    r = np.sqrt(1 - z * z)
    phi = np.pi * (1 + 5 ** 0.5) * i
    d = np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)
    R = np.linalg.lstsq(sh_basis(d), sh_basis(d @ G.T), rcond=None)[0]
    for lo, hi in ((0, 1), (1, 4), (4, 9)):           # exact zeros between bands
        R[lo:hi, :lo] = 0.0
        R[lo:hi, hi:] = 0.0
    return R
