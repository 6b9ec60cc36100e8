"""Shared UV-space rasterization: which texel centres each UV triangle covers, with barycentrics.

Texture convention (:mod:`mitsuface.types`): a ``size × size`` texture stored top row first;
texel ``(row, col)`` has its centre at ``x = col + 0.5``, ``y = row + 0.5`` in texel units, with
``x = u · size`` and ``y = (1 − v) · size``.
"""
from __future__ import annotations

import numpy as np


def uv_triangles(mesh, size: int):
    """Texel-space corners of every face's UV triangle.

    Returns ``(x, y, cross)``: x, y (F, 3) float64 texel coordinates; cross (F,) the signed
    double area (texels²; its sign gives the winding in UV space).
    """
    tri = mesh.uv[mesh.face_uv].astype(np.float64)
    x = tri[..., 0] * size
    y = (1.0 - tri[..., 1]) * size
    cross = (x[:, 1] - x[:, 0]) * (y[:, 2] - y[:, 0]) - (x[:, 2] - x[:, 0]) * (y[:, 1] - y[:, 0])
    return x, y, cross


def texel_candidates(x, y, cross, size: int, gutter: float = 0.0, budget: int = 1 << 22):
    """Yield, chunk by chunk in face order, every (face, texel) pair of the faces' bounding boxes
    (grown by ``gutter`` texels), with the barycentrics of the texel centre.

    Yields ``(face (N,) int64, rows (N,), cols (N,), w (N, 3) float64)``: the face of each pair,
    the texel, and the unclamped barycentrics of its centre (negative outside the triangle).
    Faces with a degenerate UV triangle are skipped. ``budget`` bounds the pairs per chunk.
    """
    g = float(gutter)
    c0 = np.clip(np.floor(x.min(1) - 0.5 - g), 0, size - 1).astype(np.int64)
    c1 = np.clip(np.ceil(x.max(1) - 0.5 + g), 0, size - 1).astype(np.int64)
    r0 = np.clip(np.floor(y.min(1) - 0.5 - g), 0, size - 1).astype(np.int64)
    r1 = np.clip(np.ceil(y.max(1) - 0.5 + g), 0, size - 1).astype(np.int64)
    keep = np.nonzero(np.abs(cross) > 1e-12)[0]
    bw = c1 - c0 + 1
    n_pix = bw * (r1 - r0 + 1)
    start = 0
    while start < len(keep):
        csum = np.cumsum(n_pix[keep[start:]])
        stop = start + max(1, int(np.searchsorted(csum, budget, side="right")))
        f = keep[start:stop]
        start = stop
        counts = n_pix[f]
        fi = np.repeat(np.arange(len(f)), counts)
        local = np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)
        fw = bw[f][fi]
        cols = c0[f][fi] + local % fw
        rows = r0[f][fi] + local // fw
        px, py = cols + 0.5, rows + 0.5
        xf, yf, af = x[f][fi], y[f][fi], cross[f][fi]
        w0 = ((xf[:, 1] - px) * (yf[:, 2] - py) - (xf[:, 2] - px) * (yf[:, 1] - py)) / af
        w1 = ((xf[:, 2] - px) * (yf[:, 0] - py) - (xf[:, 0] - px) * (yf[:, 2] - py)) / af
        yield f[fi], rows, cols, np.stack([w0, w1, 1.0 - w0 - w1], axis=1)
