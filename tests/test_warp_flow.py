"""§4.2 segmentation flow: η/η* adjointness, AD vs finite differences, Laplace post-process,
warp round trip and flow recovery on procedural face label maps with a known smooth warp."""
import sys
from pathlib import Path

import numpy as np
import pytest

from mitsuface.backend import mitsuba
from mitsuface import warp_flow as wf

mi = mitsuba()
import drjit as dr  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "plugins"))
from mf_seg_flow import MfSegFlow  # noqa: E402


def _tiny(seed=0, h=24, w=24, c=3):
    rng = np.random.default_rng(seed)
    a = rng.random((h, w, c)).astype(np.float32)
    b = rng.random((h, w, c)).astype(np.float32)
    # fractional parts away from integers: the bilinear warp is smooth there (no kinks)
    f = (rng.integers(-3, 4, (h, w, 2)) + rng.uniform(0.2, 0.8, (h, w, 2))).astype(np.float32)
    return a, b, f


def test_warp_adjoint():
    a, b, f = _tiny()
    lhs = np.sum(wf.warp_image(a, f).astype(np.float64) * b)
    rhs = np.sum(a.astype(np.float64) * wf.warp_adjoint(b, f))
    assert abs(lhs - rhs) < 1e-5 * abs(lhs)
    # identity and integer shift
    assert np.allclose(wf.warp_image(a, np.zeros_like(f)), a)
    shift = np.zeros_like(f); shift[..., 0] = 1.0
    assert np.allclose(wf.warp_image(a, shift)[:, :-1], a[:, 1:])


def test_loss_gradient_matches_finite_differences():
    a, b, f = _tiny(1)
    lam_n, lam_l = 1e-2, 0.5
    flow = MfSegFlow(a, b, f, lam_n, lam_l)
    assert set(flow.parameters()) == {"f"}
    loss = flow.loss()
    dr.backward(loss)
    g = np.array(dr.grad(flow.f))
    assert abs(float(loss[0]) - wf.loss_seg_np(f, a, b, lam_n, lam_l)) < 1e-4 * float(loss[0])
    eps = 1e-4
    rng = np.random.default_rng(2)
    for i, j, k in zip(rng.integers(0, 24, 12), rng.integers(0, 24, 12), rng.integers(0, 2, 12)):
        fp, fm = f.astype(np.float64), f.astype(np.float64)
        fp[i, j, k] += eps
        fm[i, j, k] -= eps
        fd = (wf.loss_seg_np(fp, a, b, lam_n, lam_l) - wf.loss_seg_np(fm, a, b, lam_n, lam_l)) / (2 * eps)
        assert abs(g[i, j, k] - fd) < 1e-4 + 1e-3 * abs(fd), (i, j, k, g[i, j, k], fd)


def test_laplace_stencil_kernel():
    assert np.isclose(wf.LAPLACE_5X5.sum(), 0.0)
    y, x = np.mgrid[0:12, 0:12].astype(np.float64)
    quad = np.stack([x * x, 3 * y * y + x * y], axis=2)
    assert np.allclose(wf.laplacian5x5(quad), [2.0, 6.0])  # exact on quadratics


def test_laplace_postprocess_dirichlet_harmonic_neumann():
    rng = np.random.default_rng(3)
    seg = wf.synthetic_labels(64)
    f = rng.normal(0, 2, (64, 64, 2)).astype(np.float32)
    out = wf.laplace_postprocess(f, seg)
    d = wf.dirichlet_mask(wf.warp_labels(seg, f))
    assert d.any() and (~d).any()
    assert np.array_equal(out[d], f[d])                       # Dirichlet pixels kept exactly
    lap = (wf.grid_laplacian(64, 64) @ out.reshape(-1, 2).astype(np.float64)).reshape(64, 64, 2)
    assert np.abs(lap[~d]).max() < 1e-4                      # harmonic (incl. Neumann border rows)
    # a constant field is reproduced everywhere; with one label (no D) f becomes its mean
    c = np.full((64, 64, 2), 1.5, np.float32)
    assert np.allclose(wf.laplace_postprocess(c, seg), 1.5, atol=1e-5)
    assert np.allclose(wf.laplace_postprocess(f, np.zeros((64, 64), np.uint8)), f.mean((0, 1)),
                       atol=1e-3)


def test_bad_input():
    seg = wf.synthetic_labels(32)
    with pytest.raises(ValueError, match="same size"):
        wf.compute_flow(seg, seg[:16])
    with pytest.raises(ValueError, match=r"\(H, W, 2\)"):
        wf.warp_image(np.zeros((32, 32)), np.zeros((32, 32, 3)))
    with pytest.raises(ValueError, match="integer labels"):
        wf.compute_flow(seg.astype(np.float32), seg)
    with pytest.raises(ValueError, match="NaN"):
        wf.laplace_postprocess(np.full((32, 32, 2), np.nan), seg)


@pytest.fixture(scope="module")
def recovered():
    """Procedural face (photo labels) and the same face warped by a known smooth field g
    (render labels = label(x + g(x)), harmonic g, max |g| = 8 px at 128²); f = compute_flow(photo, render)."""
    size = 128
    g = wf.smooth_flow(size, 8.0, seed=1, kind="harmonic")
    photo, render = wf.synthetic_labels(size), wf.synthetic_labels(size, g)
    return photo, render, g, wf.compute_flow(photo, render)


def test_round_trip_reproduces_target_labels(recovered):
    photo, render, g, f = recovered
    assert (photo == render).mean() < 0.97                    # the start is not aligned
    assert (wf.warp_labels(photo, f) == render).mean() > 0.995


def test_flow_recovery_epe(recovered):
    photo, render, g, f = recovered
    face = render > 0
    epe = np.linalg.norm(f - g, axis=2)[face]
    epe0 = np.linalg.norm(g, axis=2)[face]
    assert np.median(epe0) > 1.0 and np.percentile(epe0, 90) > 2.0
    assert np.median(epe) <= 0.5, np.median(epe)


def _band(labels, r=2):
    import cv2
    m = wf.dirichlet_mask(labels).astype(np.uint8)
    return cv2.dilate(m, np.ones((2 * r + 1, 2 * r + 1), np.uint8)).astype(bool)


def test_bump_field_recovered_on_label_boundaries():
    """A non-harmonic (Gaussian-bump) warp, max 8 px at 128²: where the labels constrain f
    (within 2 px of a label change) the flow recovers it to ≤ 0.5 px median; region interiors
    are unobservable from labels and are not asserted."""
    size = 128
    g = wf.smooth_flow(size, 8.0, seed=1, kind="bumps")
    photo, render = wf.synthetic_labels(size), wf.synthetic_labels(size, g)
    band = (render > 0) & _band(render)
    assert np.median(np.linalg.norm(g, axis=2)[band]) > 1.0
    f = wf.compute_flow(photo, render)
    assert np.median(np.linalg.norm(f - g, axis=2)[band]) <= 0.5


def test_compute_flow_at_lower_resolution_recovers_warp():
    """Flow at 128 for 256² label maps, f upsampled ×2: median EPE ≤ 1 px (0.5 px at 128)."""
    size = 256
    g = wf.smooth_flow(size, 16.0, seed=1, kind="harmonic")
    photo, render = wf.synthetic_labels(size), wf.synthetic_labels(size, g)
    f = wf.compute_flow_at(photo, render, 128)
    assert f.shape == (size, size, 2)
    face = render > 0
    assert np.median(np.linalg.norm(g, axis=2)[face]) > 2.0
    assert np.median(np.linalg.norm(f - g, axis=2)[face]) <= 1.0
    assert (wf.warp_labels(photo, f) == render).mean() > 0.99


def test_laplace_reg_gradient_equals_plain_ad():
    """_laplace_reg_dr (value without AD, gradient 2ΔᵀΔf attached elementwise) matches the
    value and the full gradient of reverse-mode AD through the Δ₅ₓ₅ tap gathers."""
    h, w = 13, 17
    rng = np.random.default_rng(5)
    vals = rng.normal(size=(2, h * w)).astype(np.float32)
    taps = wf.laplace_taps_dr(h, w)
    out = []
    for fast in (True, False):
        fx, fy = mi.Float(vals[0]), mi.Float(vals[1])
        dr.enable_grad(fx, fy)
        if fast:
            r = wf._laplace_reg_dr(fx, fy, h, w, taps)
        else:
            r = dr.sum(dr.square(wf.laplacian5x5_dr(fx, taps)) + dr.square(wf.laplacian5x5_dr(fy, taps)))
        dr.backward(r)
        out.append((float(r[0]), np.array(dr.grad(fx)), np.array(dr.grad(fy))))
    ref = np.sum(wf.laplacian5x5(vals.T.reshape(h, w, 2)) ** 2)
    assert abs(out[0][0] - ref) < 1e-4 * ref and abs(out[1][0] - ref) < 1e-4 * ref
    scale = np.abs(out[1][1]).max()
    assert np.abs(out[0][1] - out[1][1]).max() < 1e-5 * scale
    assert np.abs(out[0][2] - out[1][2]).max() < 1e-5 * scale


def test_smooth_normal_fit_recovers_tangential_components():
    """Given only the normal components n·g of a Gaussian-bump field on the label boundaries
    (tangential part zeroed: median error 1.6 px there), the smoothest field (Δ₅ₓ₅ energy)
    with those normal components recovers g on the boundaries to ≤ 0.05 px median."""
    size = 128
    g = wf.smooth_flow(size, 6.25, seed=3, kind="bumps")
    render = wf.synthetic_labels(size, g)
    n = wf.boundary_normals(render)
    d = wf.dirichlet_mask(render)
    assert np.allclose(np.linalg.norm(n[d], axis=1), 1.0)
    f_normal = (np.sum(g * n, axis=2, keepdims=True) * n).astype(np.float32)
    assert np.median(np.linalg.norm(f_normal - g, axis=2)[d]) > 1.0
    fit = wf.smooth_normal_fit(f_normal, n, d, mu=0.1, spacing=4)
    assert fit.shape == g.shape and fit.dtype == np.float32
    assert np.median(np.linalg.norm(fit - g, axis=2)[d]) <= 0.05
    with pytest.raises(ValueError, match="mu > 0"):
        wf.smooth_normal_fit(f_normal, n, d, mu=0.0)
    with pytest.raises(ValueError, match="do not match"):
        wf.smooth_normal_fit(f_normal, n[:64], d, mu=0.1)


def test_refit_in_pyramid_recovers_bump_field():
    """Opt-in refit (FlowParams.refit_*): a Gaussian-bump warp, max 8 px at 128², median EPE in
    the face ≤ 0.35 px (measured 0.24; default settings 0.54), labels still reproduced."""
    size = 128
    g = wf.smooth_flow(size, 8.0, seed=1, kind="bumps")
    photo, render = wf.synthetic_labels(size), wf.synthetic_labels(size, g)
    prm = wf.FlowParams(refit_mu=1e-2, refit_spacing=8, refit_iters=50, refit_min_size=32,
                        refit_tangential_only=True, refit_prior="lap5", refit_cycles=1,
                        refit_feature_fade=0.0)
    f = wf.compute_flow(photo, render, prm)
    face = render > 0
    assert np.median(np.linalg.norm(f - g, axis=2)[face]) <= 0.35
    assert (wf.warp_labels(photo, f) == render).mean() > 0.99


def test_default_flow_recovers_bump_field():
    """Default FlowParams (in-pyramid thin-plate refit, since 2026-12-13): a Gaussian-bump warp,
    max 8 px at 128², median EPE in the face ≤ 0.35 px (measured 0.22; refit_mu=0: 0.54)."""
    size = 128
    g = wf.smooth_flow(size, 8.0, seed=1, kind="bumps")
    photo, render = wf.synthetic_labels(size), wf.synthetic_labels(size, g)
    f = wf.compute_flow(photo, render)
    face = render > 0
    assert np.median(np.linalg.norm(f - g, axis=2)[face]) <= 0.35
    assert (wf.warp_labels(photo, f) == render).mean() > 0.99


def test_refit_feature_fade_keeps_inner_features():
    """refit_feature_fade: the fit's change of f is zero on inner-feature pixels (labels ≥ 2) of
    the render, scaled by d / fade within fade px of them, and full elsewhere."""
    from dataclasses import replace
    from scipy import ndimage as ndi
    size = 64
    g = wf.smooth_flow(size, 3.0, seed=0, kind="bumps")
    photo, render = wf.synthetic_labels(size), wf.synthetic_labels(size, g)
    f = g + np.random.default_rng(0).normal(0, 0.3, g.shape).astype(np.float32)
    nrm = wf.boundary_normals(render)
    prm = replace(wf.FlowParams(), refit_tangential_only=False)
    full = wf._refit(f, photo, nrm, prm, 4) - f
    faded = wf._refit(f, photo, nrm, prm, 4, render, 3.0) - f
    feat = render >= 2
    assert np.abs(full[feat]).max() > 1e-3
    assert np.abs(faded[feat]).max() == 0.0
    dist = ndi.distance_transform_edt(~feat)
    far = dist >= 3.0
    assert np.allclose(faded[far], full[far], atol=1e-6)
    mid = (dist > 0) & (dist < 3.0)
    assert np.allclose(faded[mid], (full * (dist / 3.0)[..., None])[mid], atol=1e-5)
