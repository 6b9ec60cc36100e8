"""Latitude-longitude environment maps exactly as Mitsuba 3.9's ``envmap`` emitter reads them.

Measured and read from ``src/emitters/envmap.cpp`` (Mitsuba 3.9.1) and checked by
``tests/test_sh.py``: an envmap image (H, W, 3), top row first, is looked up with

* **columns texel-centred in azimuth**: column ``c`` is at ``φ = 2π (c + 0.5) / W``;
* **rows "align-corners" in polar angle**: row ``r`` is at ``θ = π r / (H - 1)`` — row 0 is
  exactly the +Y pole, row H-1 the -Y pole (bilinear interpolation between rows);
* local direction ``d = (sin φ sin θ, cos θ, -cos φ sin θ)``, i.e. the image centre column
  (φ = π) looks along **+Z** (our face direction), φ = π/2 (column W/4) is **+X** (the subject's
  left), φ = 0 / 2π (the left/right image edges) is **-Z**;
* the default ``to_world`` is the identity, so local = world. We never set it.

The emitter's ``data`` parameter is **(H, W + 2, 3)**: one halo column on each side (column 0
copies the last real column, column W+1 the first) that ``parameters_changed`` refreshes. Writing
an unpadded (H, W, 3) tensor is accepted silently but is then read as a map of width W - 2 with
its content shifted by one column; :func:`pad_halo` makes the padded tensor.
"""
from __future__ import annotations

import numpy as np


def check_envmap(env: np.ndarray, who: str) -> np.ndarray:
    """Validate an (H, W, 3) float radiance map (H >= 3, W >= 2); returns float32."""
    env = np.asarray(env)
    if env.ndim != 3 or env.shape[2] != 3 or env.shape[0] < 3 or env.shape[1] < 2:
        raise ValueError(f"{who}: expected an (H, W, 3) environment map with H >= 3, W >= 2, got {env.shape}")
    if not np.all(np.isfinite(env)):
        raise ValueError(f"{who}: environment map contains NaN or Inf")
    return env.astype(np.float32, copy=False)


def envmap_angles(height: int, width: int | None = None):
    """Polar and azimuth angles of the pixel grid: ``theta`` (H,), ``phi`` (W,) radians.

    width defaults to 2·height (the usual 2:1 lat-long layout).
    """
    width = 2 * height if width is None else width
    if height < 3 or width < 2:
        raise ValueError(f"envmap_angles(): need height >= 3 and width >= 2, got {height}x{width}")
    theta = np.pi * np.arange(height) / (height - 1)
    phi = 2.0 * np.pi * (np.arange(width) + 0.5) / width
    return theta, phi


def envmap_directions(height: int, width: int | None = None) -> np.ndarray:
    """World direction of each envmap pixel: (H, W, 3) float64 unit vectors (Mitsuba's mapping)."""
    theta, phi = envmap_angles(height, width)
    th, ph = np.meshgrid(theta, phi, indexing="ij")
    return np.stack([np.sin(ph) * np.sin(th), np.cos(th), -np.cos(ph) * np.sin(th)], axis=-1)


def envmap_solid_angles(height: int, width: int | None = None) -> np.ndarray:
    """Quadrature weights (H, W) float64, steradians, summing to 4π (trapezoid in θ).

    dω = sin θ dθ dφ with dθ = π / (H - 1) (pole rows get half a step) and dφ = 2π / W.
    """
    theta, phi = envmap_angles(height, width)
    wt = np.full(height, np.pi / (height - 1))
    wt[[0, -1]] *= 0.5
    w = (np.sin(theta) * wt)[:, None] * np.full(len(phi), 2.0 * np.pi / len(phi))[None, :]
    return w * (4.0 * np.pi / w.sum())


def direction_to_pixel(dirs: np.ndarray, height: int, width: int | None = None) -> np.ndarray:
    """Continuous (row, col) of world directions (N, 3): inverse of :func:`envmap_directions`."""
    width = 2 * height if width is None else width
    d = np.asarray(dirs, np.float64)
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    u = np.mod(np.arctan2(d[:, 0], -d[:, 2]) / (2 * np.pi), 1.0)
    v = np.arccos(np.clip(d[:, 1], -1, 1)) / np.pi
    return np.stack([v * (height - 1), u * width - 0.5], axis=1)


def pad_halo(env: np.ndarray) -> np.ndarray:
    """(H, W, 3) → (H, W + 2, 3) with Mitsuba's periodic halo columns (for ``envmap.data``)."""
    return np.concatenate([env[:, -1:], env, env[:, :1]], axis=1)


def default_envmap(height: int = 64) -> np.ndarray:
    """Bundled procedural HDR studio environment: (H, 2H, 3) float32 linear RGB radiance.

    A sky gradient (cool, brighter overhead, dim warm floor) plus a warm window/sun lobe up
    and to the camera's left (subject's right, -X), in front of the face (+Z), so a frontal
    render shows soft key-light shading.
    """
    d = envmap_directions(height)
    y = d[..., 1]
    sky = np.array([0.55, 0.65, 0.85]) * (0.35 + 0.45 * np.clip(y, 0, 1))[..., None]
    ground = np.array([0.22, 0.18, 0.14]) * (0.6 + 0.4 * np.clip(-y, 0, 1))[..., None]
    env = np.where((y >= 0)[..., None], sky, ground)
    key = np.array([-0.5, 0.45, 0.74])
    key /= np.linalg.norm(key)
    lobe = np.exp(40.0 * (d @ key - 1.0))
    env = env + lobe[..., None] * np.array([9.0, 7.2, 5.0])
    return env.astype(np.float32)
