"""§4.2 Warping: the segmentation flow f, its loss L_seg, and the Laplace post-process.

The flow warps the one-hot segmentation of the photo 1(Seg(I^R)) onto the one-hot segmentation of
the synthetic render 1(Seg(I^S)) by minimising (§4.2)

    L_seg(f) = 1/N [ Σ_i (1(Seg(I^S))_i − η(1(Seg(I^R)), f)_i)²  +  λ_n Σ_x |f(x)|²
                     + λ_Δ Σ_x |Δ₅ₓ₅ f(x)|² ]

(the sum over i runs over pixels and classes; dividing by the pixel count N only makes λ and the
Adam step independent of resolution), then post-processes f by a Laplace solve (§4.2, 5-point
stencil, Dirichlet on label boundaries of Seg(I^R), Neumann on the image border).

Conventions
-----------
* ``f``: (H, W, 2) float32, **pixels**, ``f[..., 0] = dx`` (columns, +right), ``f[..., 1] = dy``
  (rows, +down), OpenCV pixel convention (the centre of pixel (col, row) is at (col, row)). f is
  defined on the pixel grid of the render I^S (the target).
* η is a **backward** bilinear warp: ``η(A, f)(x) = A(x + f(x))``; sample positions are clamped
  to the image (replicated border). η is linear in A; :func:`warp_adjoint` is its transpose.
  So ``I^W = warp_image(photo, f)`` is the photo resampled onto the render's pixel grid.
* Δ₅ₓ₅ (:data:`LAPLACE_5X5`): the fourth-order-accurate 5×5 cross stencil
  ``(−1, 16, −30, 16, −1) / 12`` along x plus the same along y (zero elsewhere in the 5×5 window),
  applied on the interior (2-pixel margin). Unlike Δ on a 2-px spacing it has no odd/even null
  space: its symbol −(2cos2ω − 32cosω + 30)/12 vanishes only at ω = 0.
* One-hot maps: (H, W, C) float32 with C = len(SEG_CLASSES) (or more if a label map needs it).

Method (:func:`compute_flow`): coarse-to-fine over an image pyramid (halving until the short side
would drop below ``min_size``); at each level the one-hot maps are area-downsampled and
Gaussian-blurred (σ = ``blur_coarse`` px at coarse levels, ``blur_fine`` at the finest) so that
gradients reach across offsets of several pixels; λ_Δ is ``lambda_lap`` at the coarse levels and
``lambda_lap_fine`` at the finest; f is optimised with Adam (Dr.Jit AD through
explicit bilinear gathers, :func:`loss_seg_dr`), then upsampled ×2 (values ×2) to the next level.
The optimisation state lives in the :class:`MfSegFlow` adapter (``plugins/mf_seg_flow.py``).

Accuracy on known warps (benchmarks/warp_flow.py, procedural face, max |g| 25 px at 512², seeds
0–2; benchmarks/results/warp_flow.json): median EPE in the face 0.27 px for harmonic fields, 1.61
px for Gaussian-bump fields. The bump-field loss is the flow *along* the label contours, which
label maps do not observe (aperture problem): at 256² (12.5 px, seed 0) the error on the render's
label boundaries is 0.18 px normal vs 0.57 px tangential (normal = gradient of the signed distance
of the render labels), at 512² 7.6 px tangential (median) on the outer face contour, which has no
feature nearby. More steps do not fix it: 3–5× the Adam steps at the fine levels, all levels ×3, lr
×2 or ×½, or one more level change the face EPE by −0.17 to +0.26 px (256², seeds 0–1) and leave
the tangential boundary error at 0.40–0.65 px; Gauss–Newton steps of L_seg on an 8- or 4-px
bilinear grid change it by < 0.03 px. The Δ₅ₓ₅ prior itself is not the limit: the smoothest field
with the *true* normal components on the boundaries has 0.002 px tangential error (Laplace-filled
EPE 0.155 px = the oracle with the true f on the Dirichlet set), but it amplifies normal errors
(iid 0.1 / 0.2 px → 0.17 / 0.38 px tangential), and L_seg has several minima along the nearly flat
tangential mode: started at the truth (512², 200 steps), Adam stays within ~0.2 px (median
tangential) of it, and at 256² at a lower L_seg than the coarse-to-fine result, whose normal
components on the outer contour are off by a correlated ~0.2–0.4 px. The first refit variants
(``FlowParams.refit_*``, :func:`smooth_normal_fit`: normal components from f, the rest from the
smoothest field, then Adam again) brought bump fields to 0.56–0.70 px (boundary band 0.25–0.41 px)
and harmonic ones to 0.20–0.24 px, but lowered the photo→render IoU (seeds 1–2: 0.887–0.948 vs
0.950) or needed 1.4–1.7× the optimisation time (see :class:`FlowParams`).
The default since 2026-12-13 refits inside the pyramid from 64² (thin-plate prior, μ 3e-2, two
rounds per level, change faded out near the inner features at the finest level): bumps 0.48 px,
harmonic 0.27 px (8 fields per kind, 3–7 not used for the choice: 0.41 / 0.28 px,
benchmarks/results/warp_flow_fields8.json), photo→render IoU 0.9491 vs 0.9495 (seeds 1–2; seeds 1–5 0.9706 vs 0.9725, the
far-side eye of 45° views loses most), 1.8× the flow time (benchmarks/results/
warp_flow.json "refit_pyramid_tp_c2_fade3", "refit_screen"; ``refit_mu=0`` turns it off).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mitsuface.backend import mitsuba
from mitsuface.segment_face import SEG_CLASSES

mi = mitsuba()
import drjit as dr  # noqa: E402

#: 1-D taps of Δ₅ₓ₅ along each axis (offsets −2..2), fourth-order accurate second derivative.
LAPLACE_TAPS = np.array([-1.0, 16.0, -30.0, 16.0, -1.0]) / 12.0
#: The full 5×5 kernel (cross shaped): LAPLACE_5X5[2 + dy, 2 + dx].
LAPLACE_5X5 = np.zeros((5, 5))
LAPLACE_5X5[2, :] += LAPLACE_TAPS
LAPLACE_5X5[:, 2] += LAPLACE_TAPS


@dataclass(frozen=True)
class FlowParams:
    """Settings of :func:`compute_flow` (defaults used by the benchmarks and the pipeline).

    lambda_n:        weight of Σ|f|² (level pixels²), per pixel.
    lambda_lap:      weight of Σ|Δ₅ₓ₅ f|² (level px / px²)², per pixel, at the coarse levels.
    lambda_lap_fine: λ_Δ at the finest levels, **finest first** (default: 0.03 at the finest
                     level; coarser levels use ``lambda_lap``, so large offsets still converge
                     under the stiffer prior). At the finest level a softer prior lets thin
                     regions (lips, a foreshortened brow) be compressed or stretched as far as
                     the labels ask: photo→render mean IoU 0.975 → 0.980 on 6 views, while the
                     bump-field boundary EPE at 128² stays ≤ 0.45 px (0.01 and no blur: 0.985,
                     but 0.55 px); benchmarks/results/warp_flow.json: "previous" vs "default".
    min_size:        coarsest pyramid level has its short side ≥ this (pixels).
    iters:           Adam iterations per level, coarsest first (the last entry repeats).
    lr:              Adam learning rate per level, coarsest first (level pixels per step).
    blur_coarse:     Gaussian σ (level pixels) applied to both one-hot maps at coarse levels.
    blur_fine:       Gaussian σ at the finest level (0 = none).
    dirichlet_band:  the post-process keeps f on the label-boundary pixels and on pixels within
                     this many pixels (Chebyshev) of them; 0 = exactly the paper's set
                     (default). 1 gains +0.003 mean IoU but costs 0.04 px of boundary EPE.
    no_laplace:      ablation: skip the Laplace post-process.
    refit_mu:        > 0: replace f by the smooth normal-constrained fit of
                     :func:`smooth_normal_fit` (weight μ of the normal-component term, per
                     Dirichlet pixel, relative to the prior energy with weight 1), then run more
                     Adam steps (in the pyramid or after it, see ``refit_min_size``); 0 = off.
                     **Default** (since 2026-12-13, benchmarks/warp_flow.py set
                     "refit_pyramid_tp_c2_fade3"): in the pyramid from 64², μ 3e-2, thin-plate
                     prior, tangential component only, 2 (fit, 50 steps) rounds per level, the
                     finest-level change faded out within 3 px of the inner features. 512², 25 px,
                     seeds 0–2: median EPE bumps 1.61 → 0.48 px, harmonic 0.27 → 0.27 px;
                     photo→render mean IoU seeds 1–2 0.9491 vs 0.9495 without refit (same run),
                     seeds 1–5 0.9706 vs 0.9725 (the far-side eye/brow of 45° views loses up to
                     0.09 IoU on seeds 3–4; fade 6 px: seeds 3–4 0.9841 vs 0.9881);
                     flow time 2.8 → 5.0 s per 512² view (1.8×, under load). ``refit_mu=0``
                     restores the previous default.
                     Measured (512², μ 1e-3, 8-px grid; benchmarks/warp_flow.py sets "refit*"):
                     2 rounds × 50 steps after a 50-step finest level: known-warp median EPE
                     bumps 1.61 → 0.62 px (full fit) / 0.60 px (tangential only), harmonic
                     0.27 → 0.21 / 0.20 px, but photo→render mean IoU on seeds 1–2 0.950 →
                     0.887 / 0.940; 1 round × 150 steps, tangential only: bumps 0.70 px,
                     harmonic 0.24 px, IoU 0.948 (default 0.950), optimisation time 1.4–1.7×
                     (under load). In the pyramid (``refit_min_size`` 64, μ 1e-2, tangential
                     only): bumps 0.56 px (boundary band 0.25 px), harmonic 0.24 px, IoU 0.943.
    refit_spacing:   node spacing (px) of the bilinear grid on which that fit is solved.
    refit_iters:     Adam iterations at the finest level after each fit.
    refit_cycles:    how many (fit, Adam) rounds (after the pyramid, or per refit level).
    refit_min_size:  > 0: refit inside the pyramid, at every level with short side ≥ this
                     (:func:`optimise_flow`); 0: after the pyramid only.
    refit_max_size:  > 0: in the pyramid, refit only levels with short side ≤ this (0 = all).
                     Skipping the finest level (256² screen): bumps 0.39 → 0.53 px.
    refit_feature_fade: > 0: at the finest level the fit's change of f is scaled by
                     min(1, d / this), d = distance (px) to the nearest render pixel of an inner
                     feature (labels ≥ 2: eyes, brows, nose, lips), so f of thin regions is kept
                     (they lost 0.01–0.03 IoU to the refit on foreshortened views).
    refit_tangential_only: take only the component along the label boundaries (t = n rotated
                     by 90°, n = :func:`boundary_normals` of the render) from the fit, keep f's
                     normal component.
    """

    lambda_n: float = 1e-6
    lambda_lap: float = 0.1
    lambda_lap_fine: tuple = (0.03,)
    min_size: int = 16
    iters: tuple = (400, 200, 100, 60, 100)
    lr: tuple = (0.02, 0.02, 0.03, 0.03, 0.03)
    blur_coarse: float = 1.5
    blur_fine: float = 0.7
    dirichlet_band: int = 0
    no_laplace: bool = False
    refit_mu: float = 3e-2
    refit_spacing: int = 8
    refit_iters: int = 50
    refit_cycles: int = 2
    refit_tangential_only: bool = True
    refit_prior: str = "thinplate"
    refit_min_size: int = 64
    refit_max_size: int = 0
    refit_feature_fade: float = 3.0

    def lambda_lap_at(self, level: int, n_levels: int) -> float:
        """λ_Δ of pyramid level ``level`` (0 = coarsest) of ``n_levels``."""
        k = n_levels - 1 - level                      # 0 = finest
        return float(self.lambda_lap_fine[k]) if k < len(self.lambda_lap_fine) else float(self.lambda_lap)


# ---------------------------------------------------------------------------- checks / helpers
def check_flow(f: np.ndarray, shape=None, who: str = "flow") -> np.ndarray:
    f = np.asarray(f)
    if f.ndim != 3 or f.shape[2] != 2:
        raise ValueError(f"{who}: expected (H, W, 2) flow, got {f.shape}")
    if shape is not None and f.shape[:2] != tuple(shape[:2]):
        raise ValueError(f"{who}: flow is {f.shape[:2]}, expected {tuple(shape[:2])}")
    if not np.all(np.isfinite(f)):
        raise ValueError(f"{who}: flow contains NaN or Inf")
    return f.astype(np.float32)


def check_labels(seg, who: str) -> np.ndarray:
    seg = np.asarray(seg)
    if seg.ndim != 2 or seg.size == 0:
        raise ValueError(f"{who}: expected (H, W) label map, got {seg.shape}")
    if not np.issubdtype(seg.dtype, np.integer):
        raise ValueError(f"{who}: expected integer labels, got {seg.dtype}")
    if seg.min() < 0:
        raise ValueError(f"{who}: labels must be ≥ 0, got {seg.min()}")
    if min(seg.shape) < 8:
        raise ValueError(f"{who}: label map {seg.shape} is too small (need ≥ 8×8)")
    return seg


def one_hot(seg: np.ndarray, n_classes: int | None = None) -> np.ndarray:
    """(H, W) integer labels → (H, W, C) float32 one-hot, C = max(len(SEG_CLASSES), max + 1)."""
    c = max(len(SEG_CLASSES), int(seg.max()) + 1) if n_classes is None else n_classes
    return (seg[..., None] == np.arange(c)).astype(np.float32)


# ---------------------------------------------------------------------------- η in numpy
def _bilinear_taps(f: np.ndarray):
    """Corner indices (4, N) into the flattened image and their weights (4, N) for η(·, f)."""
    h, w = f.shape[:2]
    rows, cols = np.mgrid[0:h, 0:w]
    x = np.clip(cols + f[..., 0].astype(np.float64), 0, w - 1).ravel()
    y = np.clip(rows + f[..., 1].astype(np.float64), 0, h - 1).ravel()
    x0 = np.minimum(np.floor(x), w - 2).astype(np.int64)
    y0 = np.minimum(np.floor(y), h - 2).astype(np.int64)
    tx, ty = x - x0, y - y0
    i00 = y0 * w + x0
    idx = np.stack([i00, i00 + 1, i00 + w, i00 + w + 1])
    wts = np.stack([(1 - tx) * (1 - ty), tx * (1 - ty), (1 - tx) * ty, tx * ty])
    return idx, wts


def warp_image(img: np.ndarray, f: np.ndarray) -> np.ndarray:
    """η(img, f): backward bilinear warp, ``out(x) = img(x + f(x))`` (clamped sample positions).

    img: (H, W) or (H, W, C) float, any units; f: (H, W, 2) px. Returns float32 of img's shape.
    (Exactly the interpolation of :func:`loss_seg_dr`; cv2.remap differs by its 1/32-px weights.)
    """
    f = check_flow(f, img.shape, "warp_image()")
    idx, wts = _bilinear_taps(f)
    a = np.asarray(img, np.float64).reshape(idx.shape[1], -1)
    out = sum(wts[k][:, None] * a[idx[k]] for k in range(4))
    return out.reshape(img.shape).astype(np.float32)


def warp_adjoint(b: np.ndarray, f: np.ndarray) -> np.ndarray:
    """η*(b, f), the transpose of A ↦ η(A, f): ⟨η(A, f), B⟩ = ⟨A, η*(B, f)⟩. Shapes as warp_image."""
    f = check_flow(f, b.shape, "warp_adjoint()")
    idx, wts = _bilinear_taps(f)
    n = idx.shape[1]
    bb = np.asarray(b, np.float64).reshape(n, -1)
    out = np.zeros_like(bb)
    for c in range(bb.shape[1]):
        for k in range(4):
            out[:, c] += np.bincount(idx[k], wts[k] * bb[:, c], minlength=n)
    return out.reshape(b.shape)


def warp_labels(seg: np.ndarray, f: np.ndarray) -> np.ndarray:
    """Nearest-neighbour η for label maps: ``out(x) = seg(round(x + f(x)))``. (H, W) like seg."""
    h, w = seg.shape
    rows, cols = np.mgrid[0:h, 0:w]
    x = np.clip(np.rint(cols + f[..., 0]), 0, w - 1).astype(np.int64)
    y = np.clip(np.rint(rows + f[..., 1]), 0, h - 1).astype(np.int64)
    return seg[y, x]


def laplacian5x5(f: np.ndarray) -> np.ndarray:
    """Δ₅ₓ₅ f on the interior: (H − 4, W − 4, ...) float64 (see :data:`LAPLACE_5X5`)."""
    f = np.asarray(f, np.float64)
    h, w = f.shape[:2]
    out = np.zeros((h - 4, w - 4) + f.shape[2:])
    for k, c in zip(range(-2, 3), LAPLACE_TAPS):
        out += c * f[2 + k:h - 2 + k, 2:w - 2] + c * f[2:h - 2, 2 + k:w - 2 + k]
    return out


def loss_seg_np(f, a_src, b_tgt, lambda_n: float, lambda_lap: float) -> float:
    """float64 reference of :func:`loss_seg_dr` (same formula; for tests)."""
    n = f.shape[0] * f.shape[1]
    idx, wts = _bilinear_taps(f)
    a = a_src.reshape(n, -1).astype(np.float64)
    r = b_tgt.reshape(n, -1) - sum(wts[k][:, None] * a[idx[k]] for k in range(4))
    return float((np.sum(r ** 2) + lambda_n * np.sum(np.asarray(f, np.float64) ** 2)
                  + lambda_lap * np.sum(laplacian5x5(f) ** 2)) / n)


# ---------------------------------------------------------------------------- L_seg in Dr.Jit
def warp_dr(a_flat, n_ch: int, h: int, w: int, fx, fy):
    """η(A, f) in Dr.Jit: list of C ``mi.Float`` (H·W) channels, differentiable in (fx, fy).

    a_flat: ``mi.Float`` (H·W·C), A flattened row-major (H, W, C); fx, fy: ``mi.Float`` (H·W) px.
    """
    idx = dr.arange(mi.UInt32, h * w)
    col = mi.Float(idx % w)
    row = mi.Float(idx // w)
    x = dr.clip(col + fx, 0.0, w - 1.0)
    y = dr.clip(row + fy, 0.0, h - 1.0)
    x0 = dr.detach(dr.minimum(dr.floor(x), w - 2.0))
    y0 = dr.detach(dr.minimum(dr.floor(y), h - 2.0))
    tx, ty = x - x0, y - y0
    i00 = mi.UInt32(y0) * w + mi.UInt32(x0)
    corners = ((i00, (1 - tx) * (1 - ty)), (i00 + 1, tx * (1 - ty)),
               (i00 + w, (1 - tx) * ty), (i00 + w + 1, tx * ty))
    return [sum(wt * dr.gather(mi.Float, a_flat, i * n_ch + c) for i, wt in corners)
            for c in range(n_ch)]


def laplace_taps(h: int, w: int) -> list:
    """[(coefficient, (M,) uint32 pixel indices)] of Δ₅ₓ₅ at the M interior pixels (2-px margin)."""
    rows, cols = np.mgrid[2:h - 2, 2:w - 2]
    centre = (rows * w + cols).ravel()
    return [(float(c), (centre + k * step).astype(np.uint32))
            for step in (1, w) for k, c in zip(range(-2, 3), LAPLACE_TAPS)]


def laplacian5x5_dr(comp, taps):
    """Δ₅ₓ₅ of one flow component ``comp`` (``mi.Float`` H·W) at the interior pixels of ``taps``."""
    return sum(c * dr.gather(mi.Float, comp, i) for c, i in taps)


def laplace_taps_dr(h: int, w: int) -> list:
    """:func:`laplace_taps` with ``mi.UInt32`` indices (build once per level, reuse per step)."""
    return [(c, mi.UInt32(i)) for c, i in laplace_taps(h, w)]


def _laplacian_adjoint_dr(lap, h: int, w: int):
    """(Δ₅ₓ₅)ᵀ of an interior field: ``lap`` ``mi.Float`` ((H − 4)·(W − 4)), zero-extended to the
    grid, correlated with the (symmetric) stencil. Returns ``mi.Float`` (H·W). No AD."""
    wi = w - 4
    pix = dr.arange(mi.UInt32, h * w)
    row, col = mi.Int32(pix // w), mi.Int32(pix % w)
    out = dr.zeros(mi.Float, h * w)
    for k, c in zip(range(-2, 3), LAPLACE_TAPS):
        for r, q in ((row, col - k), (row - k, col)):           # centre = p − offset
            ok = (r >= 2) & (r < h - 2) & (q >= 2) & (q < w - 2)
            idx = mi.UInt32(dr.select(ok, (r - 2) * wi + (q - 2), 0))
            out += float(c) * dr.gather(mi.Float, lap, idx, ok)
    return out


def _laplace_reg_dr(fx, fy, h: int, w: int, taps):
    """Σ_x |Δ₅ₓ₅ f(x)|² over the interior as an ``mi.Float`` scalar whose gradient is the exact
    2 (Δ₅ₓ₅)ᵀ Δ₅ₓ₅ f, attached elementwise: the value is computed without AD, the gradient
    enters through ``Σ ĝ·f − detach(Σ ĝ·f)`` (ĝ detached). Reverse-mode AD through the 10 tap
    gathers would instead scatter-add (atomics) onto f. With the single reduction of
    :func:`loss_seg_dr`: 1.5–2× faster per Adam step at 512² (measured under load, noisy).
    """
    with dr.suspend_grad():
        lx, ly = laplacian5x5_dr(dr.detach(fx), taps), laplacian5x5_dr(dr.detach(fy), taps)
        value = dr.sum(dr.square(lx) + dr.square(ly))
        gx, gy = 2.0 * _laplacian_adjoint_dr(lx, h, w), 2.0 * _laplacian_adjoint_dr(ly, h, w)
        dr.eval(value, gx, gy)
    lin = dr.sum(gx * fx + gy * fy)
    return value + lin - dr.detach(lin)


def loss_seg_dr(f, a_flat, b_flat, n_ch: int, lambda_n: float, lambda_lap: float, taps=None):
    """§4.2 L_seg(f) (module docstring formula) as a differentiable ``mi.Float`` scalar.

    f: ``mi.TensorXf`` (H, W, 2) px (gradients enabled by the caller); a_flat / b_flat:
    ``mi.Float`` (H·W·C) one-hot maps 1(Seg(I^R)) (warped) and 1(Seg(I^S)) (target);
    taps: :func:`laplace_taps_dr` of (H, W) (built here if None). The data and |f|² terms are
    summed per pixel in one expression (one kernel, one reduction); the Δ₅ₓ₅ term by
    :func:`_laplace_reg_dr` (same value, exact gradient, no atomics).
    """
    h, w = int(f.shape[0]), int(f.shape[1])
    n = h * w
    pix = dr.arange(mi.UInt32, n)
    fx = dr.gather(mi.Float, f.array, 2 * pix)
    fy = dr.gather(mi.Float, f.array, 2 * pix + 1)
    warped = warp_dr(a_flat, n_ch, h, w, fx, fy)
    per_pixel = lambda_n * (dr.square(fx) + dr.square(fy))
    for c in range(n_ch):
        per_pixel += dr.square(dr.gather(mi.Float, b_flat, pix * n_ch + c) - warped[c])
    loss = dr.sum(per_pixel)
    if lambda_lap > 0 and h > 4 and w > 4:
        taps = laplace_taps_dr(h, w) if taps is None else taps
        loss += lambda_lap * _laplace_reg_dr(fx, fy, h, w, taps)
    return loss / n


# ---------------------------------------------------------------------------- Laplace post-process
def dirichlet_mask(labels: np.ndarray) -> np.ndarray:
    """(H, W) bool: pixels with a 4-neighbour of a different label (§4.2 Dirichlet set)."""
    m = np.zeros(labels.shape, bool)
    dx = labels[:, 1:] != labels[:, :-1]
    dy = labels[1:, :] != labels[:-1, :]
    m[:, 1:] |= dx
    m[:, :-1] |= dx
    m[1:, :] |= dy
    m[:-1, :] |= dy
    return m


def grid_laplacian(h: int, w: int):
    """(N, N) scipy CSR 5-point graph Laplacian (degree − adjacency) with Neumann border.

    Out-of-image neighbours are dropped (zero normal derivative); rows sum to 0.
    """
    import scipy.sparse as sp
    n = h * w
    ids = np.arange(n).reshape(h, w)
    i = np.concatenate([ids[:, :-1].ravel(), ids[:-1, :].ravel()])
    j = np.concatenate([ids[:, 1:].ravel(), ids[1:, :].ravel()])
    adj = sp.coo_matrix((np.ones(2 * len(i)), (np.concatenate([i, j]), np.concatenate([j, i]))),
                        shape=(n, n)).tocsr()
    return (sp.diags(np.asarray(adj.sum(axis=1)).ravel()) - adj).tocsr()


def laplace_postprocess(f: np.ndarray, seg_photo: np.ndarray, band: int = 0) -> np.ndarray:
    """§4.2 post-process: f kept on label boundaries of Seg(I^R), harmonic elsewhere.

    Solves Δ u = 0 (5-point stencil, :func:`grid_laplacian`) with u = f on the Dirichlet set
    D = :func:`dirichlet_mask` of Seg(I^R) carried onto f's grid (``warp_labels(seg_photo, f)``,
    i.e. the pixels where the warped photo segmentation changes label) and Neumann conditions on
    the image border; ``band`` > 0 grows D by that many pixels (Chebyshev dilation,
    :attr:`FlowParams.dirichlet_band`). A 1e-9 tie to the input keeps the system regular: a
    pixel set not connected to D (e.g. a label map with one label) becomes the constant mean of f over it. Sparse direct
    solve of the symmetric system (SuperLU in symmetric mode, minimum-degree ordering on AᵀA + A:
    half the fill of COLAMD), both components at once. (Warm-started Jacobi-preconditioned CG
    needed ~2000 iterations at 512², 30× slower than this factorisation.)

    f: (H, W, 2) px; seg_photo: (H, W) integer labels of the photo. Returns (H, W, 2) float32.
    """
    from scipy.sparse.linalg import splu
    seg_photo = check_labels(seg_photo, "laplace_postprocess(): seg_photo")
    f = check_flow(f, seg_photo.shape, "laplace_postprocess()")
    h, w = seg_photo.shape
    d = dirichlet_mask(warp_labels(seg_photo, f))
    if band > 0:
        import cv2
        d = cv2.dilate(d.astype(np.uint8), np.ones((2 * band + 1, 2 * band + 1), np.uint8)) > 0
    d = d.ravel()
    if d.all():
        return f.copy()
    lap = grid_laplacian(h, w)
    u = ~d
    fv = f.reshape(-1, 2).astype(np.float64)
    a = lap[u][:, u].tocsc()
    import scipy.sparse as sp
    eps = 1e-9
    a = (a + eps * sp.identity(a.shape[0], format="csc")).tocsc()
    rhs = -(lap[u][:, d] @ fv[d]) + eps * fv[u]
    lu = splu(a, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
              options={"SymmetricMode": True})
    sol = lu.solve(np.ascontiguousarray(rhs))
    out = fv.copy()
    out[u] = sol
    return out.reshape(h, w, 2).astype(np.float32)


# ---------------------------------------------------------------------------- smooth normal fit
def boundary_normals(labels: np.ndarray, sigma: float = 1.0) -> np.ndarray:
    """(H, W, 2) float64 unit normals of the label boundaries: at each pixel the gradient (x, y)
    of the Gaussian-smoothed (σ px) signed distance of that pixel's own class (negative inside,
    so n points out of the pixel's region). Meaningful near boundaries (the Dirichlet set)."""
    from scipy import ndimage as ndi
    labels = check_labels(labels, "boundary_normals()")
    n = np.zeros(labels.shape + (2,))
    for c in np.unique(labels):
        m = labels == c
        if m.all():
            continue
        sd = ndi.distance_transform_edt(~m) - ndi.distance_transform_edt(m)
        sd = ndi.gaussian_filter(sd, sigma)
        gy, gx = np.gradient(sd)
        n[m, 0], n[m, 1] = gx[m], gy[m]
    return n / np.maximum(np.linalg.norm(n, axis=2, keepdims=True), 1e-12)


def _interp_matrix_1d(n: int, spacing: int):
    """(n, m) scipy CSR linear interpolation from nodes at 0, s, 2s, … (m = ⌈(n−1)/s⌉ + 1)."""
    import scipy.sparse as sp
    m = max(2, -(-(n - 1) // spacing) + 1)
    x = np.arange(n) / spacing
    i0 = np.minimum(np.floor(x).astype(np.int64), m - 2)
    t = x - i0
    r = np.arange(n)
    return sp.csr_matrix((np.concatenate([1 - t, t]),
                          (np.concatenate([r, r]), np.concatenate([i0, i0 + 1]))),
                         shape=(n, m))


def laplace5x5_matrix(h: int, w: int):
    """((H − 4)(W − 4), H·W) scipy CSR matrix of Δ₅ₓ₅ at the interior pixels
    (:func:`laplacian5x5`; the taps of :func:`laplace_taps`)."""
    import scipy.sparse as sp
    taps = laplace_taps(h, w)
    m = taps[0][1].size
    i = np.tile(np.arange(m), len(taps))
    j = np.concatenate([idx.astype(np.int64) for _, idx in taps])
    v = np.concatenate([np.full(m, c) for c, _ in taps])
    return sp.csr_matrix((v, (i, j)), shape=(m, h * w))


_FIT_CACHE: dict = {}


def hessian_matrices(h: int, w: int):
    """[(weight, D)]: central second differences ∂xx, ∂xy, ∂yy as ((H − 2)(W − 2), H·W) scipy
    CSR matrices at the interior pixels, weights (1, 2, 1): Σ w ‖D u‖² is the thin-plate energy."""
    import scipy.sparse as sp
    rows, cols = np.mgrid[1:h - 1, 1:w - 1]
    c = (rows * w + cols).ravel()
    m = c.size
    def op(offsets):
        i = np.tile(np.arange(m), len(offsets))
        j = np.concatenate([c + dy * w + dx for dx, dy, _ in offsets])
        v = np.concatenate([np.full(m, k) for _, _, k in offsets])
        return sp.csr_matrix((v, (i, j)), shape=(m, h * w))
    dxx = op([(-1, 0, 1.0), (0, 0, -2.0), (1, 0, 1.0)])
    dyy = op([(0, -1, 1.0), (0, 0, -2.0), (0, 1, 1.0)])
    dxy = op([(1, 1, 0.25), (-1, -1, 0.25), (1, -1, -0.25), (-1, 1, -0.25)])
    return [(1.0, dxx), (2.0, dxy), (1.0, dyy)]


#: Priors of :func:`smooth_normal_fit`: Σ|Δ₅ₓ₅ u|² (the §4.2 prior) or the thin-plate energy.
FIT_PRIORS = ("lap5", "thinplate")


def _fit_basis(h: int, w: int, spacing: int, prior: str = "lap5"):
    """(B, BᵀEB): bilinear basis (H·W, M) on nodes ``spacing`` px apart and the prior energy E
    on it (M × M), cached per (h, w, spacing, prior)."""
    import scipy.sparse as sp
    key = (h, w, spacing, prior)
    if key not in _FIT_CACHE:
        if len(_FIT_CACHE) > 4:
            _FIT_CACHE.clear()
        b = sp.kron(_interp_matrix_1d(h, spacing), _interp_matrix_1d(w, spacing)).tocsr()
        ops = [(1.0, laplace5x5_matrix(h, w))] if prior == "lap5" else hessian_matrices(h, w)
        e = None
        for wt, d in ops:
            db = (d @ b).tocsr()
            e = wt * (db.T @ db) if e is None else e + wt * (db.T @ db)
        _FIT_CACHE[key] = (b, e.tocsr())
    return _FIT_CACHE[key]


def smooth_normal_fit(f: np.ndarray, normals: np.ndarray, mask: np.ndarray, mu: float,
                      spacing: int = 4, prior: str = "lap5") -> np.ndarray:
    """Smoothest field with f's normal components on the label boundaries (aperture problem).

    Label maps observe only the component of f normal to a label boundary; along a contour f is
    set by the prior alone, and the Adam optimum leaves it off by ~0.5 px at the boundaries of
    Gaussian-bump fields (tangential error 0.57 vs normal 0.18 px at 256², max |g| 12.5 px). The
    smoothest field with the exact normal components recovers the tangential ones (0.002 px),
    so this takes the normal components from f and the rest from the prior (``prior`` "lap5":
    Σ|Δ₅ₓ₅ u|², or "thinplate": Σ|u_xx|² + 2|u_xy|² + |u_yy|²):

        f_s = argmin_u  Σ_x |Δ₅ₓ₅ u(x)|²  +  μ Σ_{x ∈ mask} (n(x)·(u(x) − f(x)))²

    with u bilinear on a grid of nodes ``spacing`` px apart (a 1e-9 ridge keeps nodes without
    data regular). A soft μ averages the per-pixel noise of f's normal components along the
    contours (a hard constraint turns it into tangential error), but also biases the fit: with
    the true normals at 512² μ 1e-3 leaves 0.09 px normal / 1.1 px tangential error on the outer
    face contour (μ 0.1: 0.007 / 0.11 px). Cost at 512², 8-px grid: ≈ 1–2 s.

    f: (H, W, 2) px; normals: (H, W, 2) unit (:func:`boundary_normals`); mask: (H, W) bool
    (the Dirichlet set); mu: weight (1/px² per pixel, same units as Σ|Δ₅ₓ₅ u|²); returns
    (H, W, 2) float32 px.
    """
    import scipy.sparse as sp
    from scipy.sparse.linalg import splu
    f = check_flow(f, None, "smooth_normal_fit()")
    h, w = f.shape[:2]
    if normals.shape != f.shape or mask.shape != (h, w):
        raise ValueError(f"smooth_normal_fit(): normals {normals.shape} / mask {mask.shape} do not "
                         f"match f {f.shape}")
    if not mu > 0 or spacing < 1 or h < 8 or w < 8:
        raise ValueError(f"smooth_normal_fit(): need mu > 0, spacing ≥ 1, f ≥ 8×8 (got {mu}, "
                         f"{spacing}, {f.shape})")
    if prior not in FIT_PRIORS:
        raise ValueError(f"smooth_normal_fit(): prior {prior!r}: expected one of {FIT_PRIORS}")
    idx = np.flatnonzero(mask.ravel())
    if idx.size == 0:
        return f.copy()
    b, ltl = _fit_basis(h, w, spacing, prior)
    m = b.shape[1]
    nv = normals.reshape(-1, 2)[idx].astype(np.float64)
    bd = b[idx]
    c = sp.hstack([sp.diags(nv[:, 0]) @ bd, sp.diags(nv[:, 1]) @ bd]).tocsr()
    d = np.sum(nv * f.reshape(-1, 2)[idx], axis=1)
    k = (sp.block_diag([ltl, ltl]) + mu * (c.T @ c) + 1e-9 * sp.identity(2 * m)).tocsc()
    lu = splu(k, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0, options={"SymmetricMode": True})
    x = lu.solve(mu * (c.T @ d))
    return np.stack([(b @ x[:m]).reshape(h, w), (b @ x[m:]).reshape(h, w)], 2).astype(np.float32)


# ---------------------------------------------------------------------------- end to end
def _seg_flow_adapter():
    """``plugins/mf_seg_flow.py``'s :class:`MfSegFlow` (``plugins/`` is not a package)."""
    import importlib.util
    import sys
    from pathlib import Path
    if "mf_seg_flow" not in sys.modules:
        path = Path(__file__).resolve().parent.parent / "plugins" / "mf_seg_flow.py"
        spec = importlib.util.spec_from_file_location("mf_seg_flow", path)
        mod = importlib.util.module_from_spec(spec)
        sys.modules["mf_seg_flow"] = mod
        spec.loader.exec_module(mod)
    return sys.modules["mf_seg_flow"].MfSegFlow


def pyramid_shapes(h: int, w: int, min_size: int) -> list:
    """[(h_l, w_l)] coarsest first; each level halves the next finer one."""
    shapes = [(h, w)]
    while min(shapes[-1]) // 2 >= min_size:
        shapes.append((shapes[-1][0] // 2, shapes[-1][1] // 2))
    return shapes[::-1]


def _level_maps(onehot: np.ndarray, shape, sigma: float) -> np.ndarray:
    import cv2
    h, w = shape
    m = onehot if onehot.shape[:2] == (h, w) else cv2.resize(onehot, (w, h),
                                                             interpolation=cv2.INTER_AREA)
    m = m.reshape(h, w, -1)
    if sigma > 0:
        m = cv2.GaussianBlur(m, (0, 0), sigma, borderType=cv2.BORDER_REPLICATE).reshape(h, w, -1)
    return np.ascontiguousarray(m, np.float32)


def _refit(f: np.ndarray, seg_photo: np.ndarray, normals: np.ndarray, params: FlowParams,
           spacing: int, seg_render: np.ndarray | None = None, fade_px: float = 0.0) -> np.ndarray:
    """One :func:`smooth_normal_fit` of f (its Dirichlet set on ``seg_photo``'s grid), whole or
    (``refit_tangential_only``) only its component along the boundaries. With ``fade_px`` > 0
    the change is scaled by min(1, d / fade_px), d = distance (px) to the nearest pixel of
    ``seg_render`` whose class is not background/skin (labels ≥ 2), so f of the inner features
    (eyes, brows, nose, lips) is kept. (H, W, 2) float32."""
    d = dirichlet_mask(warp_labels(seg_photo, f))
    fs = smooth_normal_fit(f, normals, d, params.refit_mu, spacing, params.refit_prior)
    if params.refit_tangential_only:
        t = np.stack([-normals[..., 1], normals[..., 0]], axis=2)
        delta = t * np.sum(t * (fs - f), axis=2, keepdims=True)
    else:
        delta = fs - f
    if fade_px > 0 and seg_render is not None and (seg_render >= 2).any():
        from scipy import ndimage as ndi
        dist = ndi.distance_transform_edt(seg_render < 2)
        delta = delta * np.minimum(1.0, dist / fade_px)[..., None]
    return (f + delta).astype(np.float32)


def optimise_flow(seg_photo: np.ndarray, seg_render: np.ndarray,
                  params: FlowParams = FlowParams()) -> np.ndarray:
    """Coarse-to-fine Adam minimisation of L_seg (no post-process). (H, W, 2) float32 px.

    With ``params.refit_mu`` > 0 and ``refit_min_size`` > 0, every level whose short side is ≥
    ``refit_min_size`` (and ≤ ``refit_max_size`` if > 0) runs half its Adam steps, then
    ``refit_cycles`` × (:func:`_refit` on that level's (nearest-downsampled) labels, grid spacing
    ``refit_spacing`` scaled to the level (≥ 2 px), ``refit_feature_fade`` at the finest level
    only; max(``refit_iters``, the other half) steps); with ``refit_min_size`` = 0 the refit runs
    ``refit_cycles`` times after the pyramid, each followed by ``refit_iters`` steps.
    """
    import cv2
    MfSegFlow = _seg_flow_adapter()
    n_ch = max(len(SEG_CLASSES), int(seg_photo.max()) + 1, int(seg_render.max()) + 1)
    a_full, b_full = one_hot(seg_photo, n_ch), one_hot(seg_render, n_ch)
    shapes = pyramid_shapes(*seg_photo.shape, params.min_size)
    refit = params.refit_mu > 0
    in_pyramid = refit and params.refit_min_size > 0
    f = np.zeros(shapes[0] + (2,), np.float32)

    def adam(flow, lr, steps):
        opt = mi.ad.Adam(lr=lr)
        opt["f"] = flow.f
        for _ in range(steps):
            flow.f = opt["f"]
            dr.backward(flow.loss())
            opt.step()
        return flow.numpy()

    for lvl, shape in enumerate(shapes):
        if f.shape[:2] != shape:
            f = 2.0 * cv2.resize(f, (shape[1], shape[0]), interpolation=cv2.INTER_LINEAR)
        sigma = params.blur_fine if lvl == len(shapes) - 1 else params.blur_coarse
        k = min(lvl, len(params.iters) - 1)
        lr = params.lr[min(lvl, len(params.lr) - 1)]
        flow = MfSegFlow(_level_maps(a_full, shape, sigma), _level_maps(b_full, shape, sigma), f,
                         lambda_n=params.lambda_n,
                         lambda_lap=params.lambda_lap_at(lvl, len(shapes)))
        if (in_pyramid and min(shape) >= params.refit_min_size
                and (params.refit_max_size <= 0 or min(shape) <= params.refit_max_size)):
            first = params.iters[k] // 2
            f = adam(flow, lr, first)
            if shape == seg_photo.shape:
                ph, re = seg_photo, seg_render
            else:
                ph, re = (cv2.resize(x, (shape[1], shape[0]), interpolation=cv2.INTER_NEAREST)
                          for x in (seg_photo, seg_render))
            spacing = max(2, round(params.refit_spacing * shape[0] / seg_photo.shape[0]))
            fade = params.refit_feature_fade if shape == seg_photo.shape else 0.0
            nrm = boundary_normals(re)
            for _ in range(params.refit_cycles):
                flow.f = mi.TensorXf(_refit(f, ph, nrm, params, spacing, re, fade))
                dr.enable_grad(flow.f)
                f = adam(flow, lr, max(params.refit_iters, params.iters[k] - first))
        else:
            f = adam(flow, lr, params.iters[k])
    if refit and not in_pyramid:
        normals = boundary_normals(seg_render)
        for _ in range(params.refit_cycles):
            flow.f = mi.TensorXf(_refit(f, seg_photo, normals, params, params.refit_spacing,
                                        seg_render, params.refit_feature_fade))
            dr.enable_grad(flow.f)
            f = adam(flow, lr, params.refit_iters)
    return f


def compute_flow(seg_photo: np.ndarray, seg_render: np.ndarray,
                 params: FlowParams = FlowParams()) -> np.ndarray:
    """§4.2 flow f warping 1(Seg(I^R)) onto 1(Seg(I^S)): pyramid optimisation + Laplace post-process.

    seg_photo:  (H, W) integer labels of the photo I^R (:data:`SEG_CLASSES`).
    seg_render: (H, W) integer labels of the render I^S, same size.
    Returns f (H, W, 2) float32 px on the render grid: ``warp_labels(seg_photo, f) ≈ seg_render``
    and ``warp_image(photo, f)`` is the aligned photo I^W. ``params.no_laplace`` skips the
    post-process (ablation).
    """
    seg_photo = check_labels(seg_photo, "compute_flow(): seg_photo")
    seg_render = check_labels(seg_render, "compute_flow(): seg_render")
    if seg_photo.shape != seg_render.shape:
        raise ValueError(f"compute_flow(): seg_photo {seg_photo.shape} and seg_render "
                         f"{seg_render.shape} must have the same size")
    f = optimise_flow(seg_photo, seg_render, params)
    return f if params.no_laplace else laplace_postprocess(f, seg_photo, params.dirichlet_band)


def compute_flow_at(seg_photo: np.ndarray, seg_render: np.ndarray, max_side: int,
                    params: FlowParams = FlowParams()) -> np.ndarray:
    """:func:`compute_flow` on label maps nearest-downsampled so the long side is ≤ ``max_side``,
    f then bilinearly upsampled to the input grid (values × the scale). (H, W, 2) float32 px.

    For photos larger than the flow needs (e.g. 1024 px photos, flow at 512): L_seg and the
    Laplace solve cost grow with the pixel count, and f is smooth, so it loses little.
    """
    import cv2
    seg_photo = check_labels(seg_photo, "compute_flow_at(): seg_photo")
    seg_render = check_labels(seg_render, "compute_flow_at(): seg_render")
    h, w = seg_render.shape
    s = max(h, w) / max_side
    if s <= 1.0:
        return compute_flow(seg_photo, seg_render, params)
    hs, ws = max(8, round(h / s)), max(8, round(w / s))
    small = [cv2.resize(x, (ws, hs), interpolation=cv2.INTER_NEAREST) for x in (seg_photo, seg_render)]
    f = compute_flow(small[0], small[1], params)
    up = cv2.resize(f, (w, h), interpolation=cv2.INTER_LINEAR)
    up[..., 0] *= w / ws
    up[..., 1] *= h / hs
    return up.astype(np.float32)


# ---------------------------------------------------------------------------- synthetic truth
#: Procedural face: (label, centre (x, y), semi-axes (a, b)) in units of the image size, drawn in
#: order (later ellipses on top). Labels index :data:`SEG_CLASSES`.
_FACE_ELLIPSES = ((1, (0.50, 0.50), (0.30, 0.40)), (6, (0.64, 0.35), (0.09, 0.025)),
                  (7, (0.36, 0.35), (0.09, 0.025)), (8, (0.63, 0.42), (0.06, 0.03)),
                  (9, (0.37, 0.42), (0.06, 0.03)), (2, (0.50, 0.55), (0.05, 0.10)),
                  (3, (0.50, 0.70), (0.12, 0.03)), (4, (0.50, 0.75), (0.11, 0.03)),
                  (5, (0.50, 0.725), (0.08, 0.012)))


def synthetic_labels(size: int, g: np.ndarray | None = None, jitter: np.ndarray | None = None):
    """(size, size) uint8 procedural face label map ``label(x + g(x))`` (ellipses above).

    g: (size, size, 2) px flow or None; jitter: (9, 4) offsets of (cx, cy, a, b) (size units).
    The exact backward warp of ``synthetic_labels(size)`` by g is ``synthetic_labels(size, g)``.
    """
    rows, cols = np.mgrid[0:size, 0:size].astype(np.float64)
    if g is not None:
        cols, rows = cols + g[..., 0], rows + g[..., 1]
    x, y = (cols + 0.5) / size, (rows + 0.5) / size
    out = np.zeros((size, size), np.uint8)
    for k, (lab, (cx, cy), (a, b)) in enumerate(_FACE_ELLIPSES):
        if jitter is not None:
            cx, cy, a, b = np.array([cx, cy, a, b]) + jitter[k]
        out[((x - cx) / a) ** 2 + ((y - cy) / b) ** 2 <= 1.0] = lab
    return out


def smooth_flow(size: int, max_px: float, seed: int, kind: str = "harmonic") -> np.ndarray:
    """(size, size, 2) float32 random smooth field scaled so that max |g| = ``max_px`` pixels.

    kind "harmonic": each component is Re of a random complex cubic in z = (x + iy)/size − 0.5
    (affine + z² + z³ terms), so Δg = 0 and the Laplace post-process can represent it exactly;
    "bumps": affine + 3 broad Gaussian bumps per component (σ = size/4 .. size/2.5), not harmonic.
    """
    rng = np.random.default_rng(seed)
    rows, cols = np.mgrid[0:size, 0:size].astype(np.float64) / size - 0.5
    g = np.zeros((size, size, 2))
    if kind == "harmonic":
        z = cols + 1j * rows
        for c in range(2):
            coef = rng.normal(size=4) + 1j * rng.normal(size=4)
            g[..., c] = np.real(coef[0] + coef[1] * z + 2 * coef[2] * z ** 2 + 4 * coef[3] * z ** 3)
    elif kind == "bumps":
        for c in range(2):
            g[..., c] = rng.normal() + rng.normal() * cols + rng.normal() * rows
            for _ in range(3):
                cx, cy = rng.uniform(-0.4, 0.4, 2)
                s = rng.uniform(1 / 4, 1 / 2.5)
                g[..., c] += rng.normal() * np.exp(-((cols - cx) ** 2 + (rows - cy) ** 2) / (2 * s * s))
    else:
        raise ValueError(f"smooth_flow(): kind {kind!r}: expected 'harmonic' or 'bumps'")
    g *= max_px / np.max(np.linalg.norm(g, axis=2))
    return g.astype(np.float32)
