"""Thin adapter: the segmentation-flow losses of §4.2 with the flow f as a differentiable parameter.

The math lives in :mod:`mitsuface.warp_flow` (``loss_seg_dr``: the bilinear warp η, Δ₅ₓ₅ and
L_seg); this class only owns the (H, W, 2) flow tensor ``f`` (pixels, (dx, dy), OpenCV pixel
convention, on the render grid), the two one-hot maps as Dr.Jit arrays, the cached Δ₅ₓ₅ gather
indices, and declares ``f`` in ``traverse()``. A loss needs no Mitsuba registration (it is not a
scene object), so there is no ``mi.register_*`` call.

Usage (one pyramid level of :func:`mitsuface.warp_flow.optimise_flow`)::

    flow = MfSegFlow(onehot_photo, onehot_render, f0, lambda_n=1e-4, lambda_lap=0.5)
    opt = mi.ad.Adam(lr=0.1); opt["f"] = flow.f
    for it in range(n):
        flow.f = opt["f"]; dr.backward(flow.loss()); opt.step()
    f = flow.numpy()
"""
from __future__ import annotations

import numpy as np

from mitsuface.backend import mitsuba
from mitsuface.warp_flow import check_flow, laplace_taps_dr, loss_seg_dr

mi = mitsuba()
import drjit as dr  # noqa: E402


class MfSegFlow:
    """Owns ``f`` (H, W, 2) ``mi.TensorXf`` (grad enabled) and evaluates L_seg(f).

    onehot_photo:  (H, W, C) float32, 1(Seg(I^R)) (possibly blurred), the map being warped.
    onehot_render: (H, W, C) float32, 1(Seg(I^S)), the target.
    f0:            (H, W, 2) float32 px, initial flow.
    """

    def __init__(self, onehot_photo, onehot_render, f0, lambda_n: float = 1e-4,
                 lambda_lap: float = 0.5):
        a, b = np.asarray(onehot_photo, np.float32), np.asarray(onehot_render, np.float32)
        if a.ndim != 3 or a.shape != b.shape:
            raise ValueError(f"MfSegFlow: expected two (H, W, C) one-hot maps of one shape, got "
                             f"{a.shape} and {b.shape}")
        h, w, self.n_ch = a.shape
        self.a_flat, self.b_flat = mi.Float(a.ravel()), mi.Float(b.ravel())
        self.f = mi.TensorXf(check_flow(f0, (h, w), "MfSegFlow"))
        dr.enable_grad(self.f)
        self.lambda_n, self.lambda_lap = float(lambda_n), float(lambda_lap)
        self._taps = laplace_taps_dr(h, w) if h > 4 and w > 4 else None

    def traverse(self, callback):
        """Declare the differentiable parameter (Mitsuba plugin protocol)."""
        callback.put("f", self.f, mi.ParamFlags.Differentiable)

    def parameters(self) -> dict:
        """{name: differentiable parameter}, the same set as :meth:`traverse`."""
        return {"f": self.f}

    def loss(self):
        """§4.2 L_seg(f) as a ``mi.Float`` scalar (see :func:`mitsuface.warp_flow.loss_seg_dr`)."""
        return loss_seg_dr(self.f, self.a_flat, self.b_flat, self.n_ch, self.lambda_n,
                           self.lambda_lap, self._taps)

    def numpy(self) -> np.ndarray:
        """Current f as (H, W, 2) float32 px."""
        return np.array(dr.detach(self.f), np.float32)
