"""Thin adapter: SH coefficients as a differentiable parameter driving an ``envmap`` emitter.

The math lives in :mod:`mitsuface.sh` (``sh_to_envmap_dr``) and :mod:`mitsuface.envmap` (the
halo padding); this class only owns the (9, 3) coefficient tensor, declares it in
``traverse()`` and writes the clamped, halo-padded (H, 2H + 2, 3) tensor into the emitter's
``data`` parameter, keeping the AD graph from ``data`` back to ``coeffs``.

Usage (lighting estimation)::

    light = MfSHEnvmap(coeffs0, height=32)
    params = mi.traverse(scene)
    opt = mi.ad.Adam(lr=0.05); opt["coeffs"] = light.coeffs
    for it in range(n):
        light.coeffs = opt["coeffs"]; light.write(params)   # params.update() inside
        img = mi.render(scene, params, seed=it); loss = ...; dr.backward(loss); opt.step()
"""
from __future__ import annotations

import numpy as np

from mitsuface.backend import mitsuba
from mitsuface.sh import check_coeffs, sh_to_envmap_dr

mi = mitsuba()
import drjit as dr  # noqa: E402


class MfSHEnvmap:
    """Owns ``coeffs`` (9, 3) ``mi.TensorXf`` (grad enabled) for an envmap of ``height`` rows."""

    def __init__(self, coeffs: np.ndarray, height: int = 32):
        self.coeffs = mi.TensorXf(check_coeffs(coeffs, "MfSHEnvmap").astype(np.float32))
        dr.enable_grad(self.coeffs)
        self.height = int(height)

    def traverse(self, callback):
        """Declare the differentiable parameter (Mitsuba plugin protocol)."""
        callback.put("coeffs", self.coeffs, mi.ParamFlags.Differentiable)

    def envmap_tensor(self):
        """(H, 2H + 2, 3) ``mi.TensorXf``: clamped SH radiance with Mitsuba's halo columns."""
        env = dr.maximum(sh_to_envmap_dr(self.coeffs, self.height), 0.0)
        h, w = self.height, 2 * self.height
        # halo: [last column, columns 0..W-1, first column] per row, as in mitsuface.envmap.pad_halo
        src = np.concatenate([[w - 1], np.arange(w), [0]])
        idx = (np.arange(h)[:, None, None] * w + src[None, :, None]) * 3 + np.arange(3)[None, None, :]
        return mi.TensorXf(dr.gather(mi.Float, env.array, mi.UInt32(idx.ravel().astype(np.uint32))),
                           (h, w + 2, 3))

    def write(self, params, key: str = "envmap.data"):
        """Write the envmap into ``params[key]`` (a ``mi.SceneParameters``) and update the scene."""
        if key not in params:
            raise KeyError(f"MfSHEnvmap.write(): scene has no parameter {key!r}")
        params[key] = self.envmap_tensor()
        params.update()

