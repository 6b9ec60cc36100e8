"""§4.4 geometry refinement: regularizers (zero cases, bumps, Dr.Jit gradients vs FD), vertex
gradients of the surrogate-texture scene vs FD, and a single-view refine_view smoke test."""
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
from meshes_for_tests import checker, uv_sphere  # noqa: E402

from mitsuface.backend import mitsuba  # noqa: E402
from mitsuface.camera import Camera  # noqa: E402
from mitsuface.refine_geometry import (L_edge, L_laplace, L_photo, mean_edge_length,  # noqa: E402
                                       mesh_edges, one_ring)


def _setup():
    mesh = uv_sphere(8, 10, 0.1)
    V = mesh.vertices.astype(np.float64)
    e = mesh_edges(mesh.faces)
    return mesh, V, e, one_ring(mesh.faces, len(V)), mean_edge_length(V, e)


def _rot(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _f(x):
    mi = mitsuba()
    return mi.Float(np.asarray(x, np.float32).ravel())


def _ad_and_fd(fn, v, d, h=1e-4):
    """Directional derivative of the scalar ``fn`` at ``v`` along ``d``: (Dr.Jit AD, central FD)."""
    x = _f(v)
    import drjit as dr
    dr.enable_grad(x)
    dr.backward(fn(x))
    ad = float(np.dot(np.array(dr.grad(x), np.float64), d.ravel()))
    fd = (float(fn(_f(v + h * d))[0]) - float(fn(_f(v - h * d))[0])) / (2 * h)
    return ad, fd


def test_regularizers_zero_for_rest_and_rigid_positive_for_bump():
    mesh, V, e, ring, s = _setup()
    v0 = _f(V)
    moved = V + np.array([0.03, -0.02, 0.01])
    rigid = V @ _rot(0.4).T + np.array([0.01, 0.02, 0.0])
    assert float(L_laplace(v0, v0, ring, s)[0]) == 0
    assert float(L_laplace(_f(moved), v0, ring, s)[0]) < 1e-10
    assert float(L_edge(v0, v0, e, s)[0]) == 0
    assert float(L_edge(_f(rigid), v0, e, s)[0]) < 1e-10
    bump = V.copy()
    bump[5] *= 1.1
    assert float(L_laplace(_f(bump), v0, ring, s)[0]) > 1e-4
    assert float(L_edge(_f(bump), v0, e, s)[0]) > 1e-4
    # L_laplace is of the displacements, not the positions: a bumpy v0 itself costs nothing
    assert float(L_laplace(_f(bump), _f(bump), ring, s)[0]) == 0


def test_laplace_vertex_weights_scale_each_vertex_term():
    """L_laplace(ω) = 1/V Σ ω_i ‖Δd_i‖²: ω = 1 is the plain term; ω = 3 on the bumped vertex and
    its one-ring (the only nonzero terms) triples it; ω = 3 elsewhere changes nothing; a rigid
    shift still costs nothing."""
    mi = mitsuba()
    mesh, V, e, ring, s = _setup()
    v0 = _f(V)
    bump = V.copy()
    bump[5] *= 1.1
    plain = float(L_laplace(_f(bump), v0, ring, s)[0])
    near = np.zeros(len(V), bool)
    near[5] = True
    near[ring.rows[ring.cols == 5]] = True
    w_near, w_far = np.where(near, 3.0, 1.0), np.where(near, 1.0, 3.0)
    assert float(L_laplace(_f(bump), v0, ring, s, mi.Float(np.ones(len(V), np.float32)))[0]) == pytest.approx(plain, rel=1e-6)
    assert float(L_laplace(_f(bump), v0, ring, s, mi.Float(w_near.astype(np.float32)))[0]) == pytest.approx(3 * plain, rel=1e-5)
    assert float(L_laplace(_f(bump), v0, ring, s, mi.Float(w_far.astype(np.float32)))[0]) == pytest.approx(plain, rel=1e-5)
    moved = V + np.array([0.03, -0.02, 0.01])
    assert float(L_laplace(_f(moved), v0, ring, s, mi.Float(w_near.astype(np.float32)))[0]) < 1e-10


@pytest.mark.parametrize("which", ["edge", "laplace"])
def test_regularizer_gradients_match_finite_differences(which):
    mesh, V, e, ring, s = _setup()
    rng = np.random.default_rng(0)
    v = V + 0.004 * rng.standard_normal(V.shape)
    d = rng.standard_normal(V.shape)
    v0 = _f(V)
    fn = (lambda x: L_edge(x, v0, e, s)) if which == "edge" else (lambda x: L_laplace(x, v0, ring, s))
    ad, fd = _ad_and_fd(fn, v, d)
    assert abs(ad - fd) < 2e-3 * abs(fd), (ad, fd)


def test_photo_loss_ignores_background_and_bad_shapes():
    mi = mitsuba()
    r = np.zeros((4, 5, 3), np.float32)
    p = np.ones((4, 5, 3), np.float32)
    m = np.zeros((4, 5), bool)
    m[:2] = True
    p[2:] = 7.0  # background differs a lot: ignored
    assert abs(float(L_photo(mi.TensorXf(r), p, m)[0]) - 3.0) < 1e-6
    with pytest.raises(ValueError, match=r"\(4, 5, 3\) photo"):
        L_photo(mi.TensorXf(r), p[:3], m)


def _scene_fd(yaw, weight):
    """Directional derivative of the refine scene render vs central FD (prb_projective)."""
    import drjit as dr
    from mitsuface.scene import build_refine_scene
    mi = mitsuba()
    mesh = uv_sphere(10, 11, 0.1)
    cam = Camera.orbit(yaw, 10, 0.45, fov_deg=40, width=48, height=48)
    scene = build_refine_scene(mesh, checker(64, 8), cam, spp=64)
    params = mi.traverse(scene)
    index, _, _ = mesh.split_for_render()
    V = mesh.vertices.astype(np.float64)
    n = V / np.linalg.norm(V, axis=1, keepdims=True)
    c = np.einsum("ij,ij->i", n, (cam.center[None] - V) / np.linalg.norm(cam.center[None] - V, axis=1, keepdims=True))
    delta = weight(n, c)[index].astype(np.float32).ravel()
    key = "head.vertex_positions"
    P0 = np.array(params[key])
    imgs = []
    for sgn in (1, -1):
        params[key] = mi.Float(P0 + sgn * 1e-3 * delta)
        params.update()
        imgs.append(np.array(mi.render(scene, params, seed=0, spp=1024), np.float64))
    fd = (imgs[0] - imgs[1]) / 2e-3
    pos = mi.Float(P0)
    dr.enable_grad(pos)
    params[key] = pos
    params.update()
    dr.set_grad(pos, mi.Float(delta))
    img = mi.render(scene, params, seed=1, spp=512)
    dr.forward_to(img)
    ad = np.array(dr.grad(img), np.float64)
    return float(np.sum(ad * fd) / (np.linalg.norm(ad) * np.linalg.norm(fd))), ad, fd


def test_refine_scene_interior_gradient_through_texture_lookup():
    """Front-facing vertices slide tangentially: the derivative is only the texture's UV motion."""
    tang = lambda n, c: np.cross(n, [0.0, 1.0, 0.3]) * np.clip((c - 0.55) / 0.2, 0, 1)[:, None]  # noqa: E731
    cos, ad, fd = _scene_fd(20, tang)
    assert cos > 0.98, cos


def test_refine_scene_silhouette_gradient():
    """Vertices near the contour move radially: only the projective boundary term sees it."""
    radial = lambda n, c: n * np.clip(1 - np.abs(c) / 0.35, 0, 1)[:, None]  # noqa: E731
    cos, ad, fd = _scene_fd(160, radial)
    assert cos > 0.8, cos


def test_refine_view_reduces_photo_loss_on_synthetic_subject():
    """Truth-camera render of a subject as I^R, T projected onto the template: L_photo drops."""
    from mitsuface.project_photons import project_photons
    from mitsuface.refine_geometry import Weights, photo_loss, refine_view
    from mitsuface.render import render
    from mitsuface.synth import coverage, make_subject, view_camera
    from mitsuface.template import load_template
    t = load_template("makehuman")
    subject = make_subject(t, 1, albedo_size=256)
    _, cam = view_camera("front", 1, 96)
    alpha = coverage(subject.mesh, cam)[..., None]
    photo = (alpha * render(subject.mesh, subject.albedo, cam, "ambient", spp=32)).astype(np.float32)
    tex, _ = project_photons(photo, t.mesh, cam, 256)
    mask = np.ones((96, 96), bool)
    res = refine_view(t.mesh, tex, cam, photo, mask, 8, Weights())
    assert len(res.history["L_photo"]) == 8 and res.mesh.vertices.shape == t.mesh.vertices.shape
    before, after = photo_loss(t.mesh, tex, cam, photo, mask), photo_loss(res.mesh, tex, cam, photo, mask)
    assert after < 0.9 * before, (before, after)
    # the welded mesh moved, but stayed a small, regularized refinement
    move = np.linalg.norm(res.mesh.vertices - t.mesh.vertices, axis=1)
    assert 0 < move.max() < 0.01


# ------------------------------------------------------------------------------ §4.3 L_sem
def _sem_setup(size=48):
    from mitsuface.refine_geometry import sample_points
    mesh = uv_sphere(8, 10, 0.1)
    cam = Camera.orbit(15, 10, 0.45, fov_deg=40, width=size, height=size)
    return mesh, cam, sample_points(mesh, cam)


def _projections(mesh_vertices, faces, samples, cam):
    p = np.einsum("jc,jcx->jx", samples.bary.astype(np.float64),
                  np.asarray(mesh_vertices, np.float64)[faces[samples.face]])
    return cam.project(p)


def test_sample_points_project_to_their_pixel_centres():
    mesh, cam, smp = _sem_setup()
    assert len(smp.face) > 200 and smp.bary.shape == (len(smp.face), 3)
    err = np.abs(_projections(mesh.vertices, mesh.faces, smp, cam) - smp.pixel).max()
    assert err < 1e-3, err
    # a mask restricts the samples; a wrong-size mask is refused
    from mitsuface.refine_geometry import sample_points
    m = np.zeros((48, 48), bool)
    m[:, :24] = True
    half = sample_points(mesh, cam, m)
    assert 0 < len(half.face) < len(smp.face) and half.pixel[:, 0].max() < 24
    with pytest.raises(ValueError, match=r"\(48, 48\) mask"):
        sample_points(mesh, cam, m[:10])


def test_L_sem_gradient_matches_finite_differences():
    from mitsuface.refine_geometry import L_sem
    mesh, cam, smp = _sem_setup()
    rng = np.random.default_rng(1)
    V = mesh.vertices.astype(np.float64)
    tgt = smp.pixel + rng.normal(0, 1.5, smp.pixel.shape)
    v = V + 0.002 * rng.standard_normal(V.shape)
    d = rng.standard_normal(V.shape)
    fn = lambda x: L_sem(x, mesh.faces, smp, cam, tgt)  # noqa: E731
    ad, fd = _ad_and_fd(fn, v, d)
    assert abs(ad - fd) < 1e-2 * abs(fd), (ad, fd)
    # and the value is the mean squared pixel distance, computed in numpy
    ref = np.mean(np.sum((_projections(v, mesh.faces, smp, cam) - tgt) ** 2, axis=1))
    assert abs(float(fn(_f(v))[0]) - ref) < 1e-3 * ref


def _minimise_sem(mesh, smp, cam, tgt, iters=100):
    import drjit as dr
    from mitsuface.refine_geometry import L_sem
    mi = mitsuba()
    opt = mi.ad.Adam(lr=4e-4)
    opt["v"] = _f(mesh.vertices)
    for _ in range(iters):
        dr.backward(L_sem(opt["v"], mesh.faces, smp, cam, tgt))
        opt.step()
    return np.array(opt["v"], np.float64).reshape(-1, 3)


def test_L_sem_optimum_follows_a_shifted_photo_segmentation():
    """Photo segmentation = render segmentation shifted by +d px: compute_flow gives f ≈ +d on
    the render grid, and minimising L_sem moves the sample points' projections by +d."""
    from mitsuface.refine_geometry import sem_targets
    from mitsuface.render import raycast
    from mitsuface.warp_flow import compute_flow
    mesh, cam, smp = _sem_setup()
    d = np.array([2.0, -1.0])  # (dx, dy) px
    rc = raycast(mesh, cam)
    p = np.nan_to_num(rc["position"])  # four labelled regions, so f is pinned inside the silhouette too
    seg_render = np.where(rc["mask"], 1 + (p[..., 0] > 0.02) + 2 * (p[..., 1] > 0.0), 0).astype(np.int32)
    seg_photo = np.roll(seg_render, (int(d[1]), int(d[0])), axis=(0, 1))  # photo(x) = render(x - d)
    flow = compute_flow(seg_photo, seg_render)
    f_s = flow[smp.pixel[:, 1].astype(int), smp.pixel[:, 0].astype(int)]
    assert np.abs(np.median(f_s, axis=0) - d).max() < 0.2, np.median(f_s, axis=0)
    for f in (np.broadcast_to(d.astype(np.float32), flow.shape), flow):
        v = _minimise_sem(mesh, smp, cam, sem_targets(smp, f))
        shift = _projections(v, mesh.faces, smp, cam) - smp.pixel
        assert np.abs(shift.mean(axis=0) - d).max() < 0.3, shift.mean(axis=0)
        assert np.sign(shift.mean(axis=0)).tolist() == np.sign(d).tolist()


# ------------------------------------------------------------------------------ §4.4 multi-view
def _two_view_toy():
    from mitsuface.refine_geometry import RefineView
    from mitsuface.render import raycast
    from mitsuface.scene import build_refine_scene
    mi = mitsuba()
    mesh = uv_sphere(14, 16, 0.1)
    V = mesh.vertices.astype(np.float64)
    truth = mesh.with_vertices((V * [1.06, 0.95, 1.0] + [0.003, 0.0, 0.0]).astype(np.float32))
    tex = checker(64, 8)
    views, vis = [], np.zeros(len(V), bool)
    for yaw in (0, 60):
        cam = Camera.orbit(yaw, 5, 0.45, fov_deg=35, width=96, height=96)
        img = mi.render(build_refine_scene(truth, tex, cam, spp=64), seed=7, spp=64)
        views.append(RefineView(tex, cam, np.array(img, np.float32)[..., :3], np.ones((96, 96), bool)))
        rc = raycast(mesh, cam)
        vis[np.unique(mesh.faces[rc["face_id"][rc["mask"]]])] = True
    err = lambda m: float(np.linalg.norm(m.vertices[vis] - truth.vertices[vis], axis=1).mean())  # noqa: E731
    return mesh, views, err


def test_refine_views_two_views_recover_deformed_sphere():
    """Photos rendered from a stretched, shifted sphere (same texture) in two views: refining the
    round sphere against both lowers the mean distance of visible vertices to the truth ≥ 30 %."""
    from mitsuface.refine_geometry import Weights, refine_views
    mesh, views, err = _two_view_toy()
    res = refine_views(mesh, views, 20, Weights(lr=5e-4))
    before, after = err(mesh), err(res.mesh)
    assert before > 4e-3, before
    assert after < 0.7 * before, (before, after)
    assert res.history["L_photo"][-1] < 0.5 * res.history["L_photo"][0]
    assert res.history["L_sem"] == [0.0] * 20  # no flows given


def test_refine_views_bad_input():
    from dataclasses import replace
    from mitsuface.refine_geometry import refine_views
    mesh, views, _ = _two_view_toy()
    with pytest.raises(ValueError, match="at least one view"):
        refine_views(mesh, [], 1)
    with pytest.raises(ValueError, match=r"view 1: expected \(96, 96, 2\) flow"):
        refine_views(mesh, [views[0], replace(views[1], flow=np.zeros((96, 96), np.float32))], 1)


def test_refine_views_rest_mesh_anchors_the_regularizers():
    """With only L_edge + L_laplace (no photo, no flow) v^k is a stationary point when the
    regularizers compare with v^k itself (rest=None); with rest = v⁰ ≠ v^k they pull v back
    towards v⁰'s shape (the accumulated deformation of earlier outer iterations is not free)."""
    from mitsuface.refine_geometry import Weights, refine_views
    mesh, views, _ = _two_view_toy()
    V = mesh.vertices.astype(np.float64)
    bumped = mesh.with_vertices((V * (1.0 + 0.15 * np.clip(V[:, 2:3], 0, None) / 0.1)).astype(np.float32))
    w = Weights(photo=0.0, sem=0.0, edge=1.0, laplace=10.0, lr=2e-4)
    same = refine_views(bumped, views, 30, w)
    assert same.history["L_edge"][0] == 0.0 and same.history["L_laplace"][0] == 0.0
    assert np.abs(same.mesh.vertices - bumped.vertices).max() < 1e-6
    anchored = refine_views(bumped, views, 30, w, rest=mesh)
    h = anchored.history
    assert h["L_edge"][0] > 0 and h["L_laplace"][0] > 0
    assert h["L_edge"][-1] + 10 * h["L_laplace"][-1] < 0.5 * (h["L_edge"][0] + 10 * h["L_laplace"][0])
    with pytest.raises(ValueError, match="rest mesh"):
        refine_views(bumped, views, 1, w, rest=uv_sphere(6, 8, 0.1))
    # per-vertex L_laplace weights: 0 on the vertices that moved frees them (no pull back), and
    # a wrong shape or a negative weight is refused
    lw = np.where(np.abs(V - bumped.vertices).max(1) > 0, 0.0, 1.0)
    free = refine_views(bumped, views, 30, Weights(photo=0.0, sem=0.0, edge=0.0, laplace=10.0,
                                                    lr=2e-4), rest=mesh, laplace_weight=lw)
    assert free.history["L_laplace"][0] < h["L_laplace"][0]
    with pytest.raises(ValueError, match="laplace_weight"):
        refine_views(bumped, views, 1, w, laplace_weight=np.ones(3))
    with pytest.raises(ValueError, match="laplace_weight"):
        refine_views(bumped, views, 1, w, laplace_weight=-np.ones(len(V)))


def test_refine_schedule_front_first_then_all_views_with_updates():
    """Outer schedule with stand-in re-align/re-flow/re-project callables (no heavy stages)."""
    from mitsuface.refine_geometry import Weights, refine_schedule
    mesh, views, _ = _two_view_toy()
    calls = []

    def realign(m, vw):
        calls.append(("align", id(vw.camera)))
        return vw.camera

    def reflow(m, vw):
        calls.append(("flow", m.n_vertices))
        return np.zeros((96, 96, 2), np.float32)

    def reproject(m, vw):
        calls.append(("proj", vw.flow is not None))  # sees the new flow: called after reflow
        return vw.texture

    def remask(m, vw):
        calls.append(("mask", vw.flow is not None))
        return np.ones((96, 96), bool)

    res, out = refine_schedule(mesh, views, 2, 2, Weights(), front=0, realign=realign,
                               reflow=reflow, reproject=reproject, remask=remask)
    h = res.history["outer"]
    assert len(h) == 2 and len(h[0]["E"]) == 2
    assert [c[0] for c in calls] == ["align", "flow", "mask", "proj"] * 2  # before outer 1, both views
    assert out[1].sem_mask is not None and views[1].sem_mask is None
    calls.clear()
    res, _ = refine_schedule(mesh, views, 1, 1, Weights(), front_first=False)
    assert calls == [] and len(res.history["outer"]) == 1
    assert res.history["outer"][0]["L_photo"][0] > 1.5 * h[0]["L_photo"][0]  # both views summed
    assert all(c[1] is True for c in calls if c[0] == "proj")
    assert out[0].flow is not None and out[1].flow is not None and views[0].flow is None
    assert h[0]["L_sem"][0] == 0.0 and h[1]["L_sem"][0] < 1e-6  # zero flow: samples at their pixels
    with pytest.raises(ValueError, match="outer must be >= 1"):
        refine_schedule(mesh, views, 0, 1)


# ------------------------------------------------------------------------------ Large Steps
def _sem_only_toy():
    """A sphere deformed by a smooth field (stretch + bump), seen by four cameras around it; each
    view's flow is the true screen motion of its sample points (an oracle L_sem, no rendering),
    so the optimum of Σ_k L_sem^k is the deformed sphere."""
    from mitsuface.refine_geometry import RefineView, sample_points
    mesh = uv_sphere(16, 20, 0.1)
    V = mesh.vertices.astype(np.float64)
    bump = 0.012 * np.exp(-np.sum((V - [0.0, 0.05, 0.085]) ** 2, axis=1) / (2 * 0.04 ** 2))
    truth = V * [1.05, 0.96, 1.0] + bump[:, None] * V / 0.1
    views = []
    for yaw in (0, 90, 180, 270):
        cam = Camera.orbit(yaw, 15, 0.45, fov_deg=35, width=64, height=64)
        smp = sample_points(mesh, cam)
        flow = np.zeros((64, 64, 2), np.float32)
        flow[smp.pixel[:, 1].astype(int), smp.pixel[:, 0].astype(int)] = \
            _projections(truth, mesh.faces, smp, cam) - smp.pixel
        views.append(RefineView(np.zeros((4, 4, 3), np.float32), cam, np.zeros((64, 64, 3), np.float32),
                                np.ones((64, 64), bool), flow=flow))
    err = lambda m: float(np.linalg.norm(m.vertices - truth, axis=1).mean())  # noqa: E731
    return mesh, views, err


def test_largesteps_recovers_smooth_deformation_better_than_plain_adam():
    """Same oracle L_sem, same iterations: uniform Adam on the Large Steps variable u = (I+λL)v
    gets much closer to the truth than Adam on v (whose per-vertex steps leave unseen or sparsely
    sampled vertices behind and roughen the surface)."""
    from mitsuface.refine_geometry import Weights, refine_views
    mesh, views, err = _sem_only_toy()
    plain = refine_views(mesh, views, 60, Weights(photo=0.0, sem=1.0, edge=0, laplace=0, lr=2e-4))
    ls = refine_views(mesh, views, 60, Weights(photo=0.0, sem=1.0, edge=0, laplace=0, lr=3e-3,
                                               largesteps=10.0))
    before = err(mesh)
    assert before > 3e-3, before
    assert err(ls.mesh) < 0.25 * before, (before, err(ls.mesh))
    assert err(ls.mesh) < 0.7 * err(plain.mesh), (err(plain.mesh), err(ls.mesh))
    assert ls.history["L_photo"] == [0.0] * 60  # photo weight 0: nothing rendered
    assert ls.history["L_sem"][-1] < 0.05 * ls.history["L_sem"][0]
    # (plain Adam reaches a *lower* L_sem, 0.003 vs 0.06 px², at a 2× larger vertex error: each
    # sample only pins its own view's 2D projection, so per-vertex steps fit them with a rough,
    # wrong surface; measured before 3.96 mm, plain 1.36 mm, Large Steps 0.63 mm)


def test_boundary_band():
    from mitsuface.refine_geometry import boundary_band
    seg = np.zeros((20, 20), np.int32)
    seg[5:15, 5:15] = 1
    seg[5:15, 10:15] = 2
    b = boundary_band(seg, 2.0)
    assert b[5, 7] and b[4, 7] and b[10, 9] and b[10, 10]  # outer boundary and the 1|2 edge
    assert not b[0, 0] and not b[10, 7] and not b[19, 19]  # ≥ 2 px from every edge
    assert not boundary_band(np.ones((6, 6), np.int32), 3.0).any()
    with pytest.raises(ValueError, match=r"\(H, W\) labels"):
        boundary_band(np.zeros((4, 4, 2)), 1.0)


def test_sample_points_min_cos_drops_grazing_points():
    from mitsuface.refine_geometry import sample_points
    mesh, cam, smp = _sem_setup()
    assert len(sample_points(mesh, cam, None, 0.0).face) == len(smp.face)  # all face the camera
    front = sample_points(mesh, cam, None, 0.5)
    assert 0.5 * len(smp.face) < len(front.face) < len(smp.face)
    # the dropped points are the ones near the silhouette: far from the sphere's image centre
    centre = cam.project(np.zeros((1, 3)))[0]
    r_all = np.linalg.norm(smp.pixel - centre, axis=1)
    assert np.linalg.norm(front.pixel - centre, axis=1).max() < r_all.max()


def test_sem_mask_band_and_excluded_regions():
    from mitsuface.project_photons import render_segmentation
    from mitsuface.refine_geometry import boundary_band, sem_mask
    from mitsuface.synth import label_map
    from mitsuface.template import load_template
    t = load_template("makehuman")
    cam = Camera.orbit(70, 0, 0.6, target=np.array([0.0, 0.0, 0.03]), fov_deg=30, width=96, height=96)
    seg = render_segmentation(t, t.mesh, cam)
    ears = label_map(t, t.mesh, cam) == t.region_id("ears")
    assert ears.sum() > 20  # the ear is in view
    full = sem_mask(t, t.mesh, cam, seg, band_px=0, exclude=())
    assert np.array_equal(full, seg > 0)
    m = sem_mask(t, t.mesh, cam, seg, band_px=2.0, exclude=("ears",))
    assert not (m & ears).any() and m.any()
    assert np.array_equal(m, (seg > 0) & boundary_band(seg, 2.0) & ~ears)
    with pytest.raises(ValueError, match=r"\(96, 96\) seg_render"):
        sem_mask(t, t.mesh, cam, seg[:10])


def test_label_edge_band_separates_label_edges_from_occluding_contours():
    from mitsuface.refine_geometry import boundary_band, label_edge_band
    seg = np.zeros((30, 30), np.int32)
    seg[5:20, 5:25] = 1                       # the face
    covered = np.zeros((30, 30), bool)
    covered[5:28, 5:25] = True                # a neck below it: covered, background class
    band = label_edge_band(seg, covered, 3.0)
    assert band[19, 15] and band[17, 15]      # face pixels just above the neck (the chin line)
    assert not band[15, 5] and not band[5, 15]  # the occluding contour left and top
    assert not band[10, 15]                   # the interior
    assert not label_edge_band(seg, seg > 0, 3.0).any()   # no covered background: no label edge
    face_band = (seg > 0) & boundary_band(seg, 2.0)
    assert (face_band & ~band)[15, 5] and not (face_band & ~band)[19, 15]
    with pytest.raises(ValueError, match="differ"):
        label_edge_band(seg, covered[:5], 1.0)


def test_sem_mask_without_label_edges_keeps_the_occluding_contour():
    from mitsuface.project_photons import render_segmentation
    from mitsuface.refine_geometry import inner_edge_band, label_edge_band, sem_mask
    from mitsuface.synth import BACKGROUND_LABEL, label_map
    from mitsuface.template import load_template
    t = load_template("makehuman")
    cam = Camera.orbit(0, 0, 0.6, target=np.array([0.0, -0.02, 0.03]), fov_deg=30, width=128, height=128)
    seg = render_segmentation(t, t.mesh, cam)
    labels = label_map(t, t.mesh, cam)
    covered = labels != BACKGROUND_LABEL
    assert ((seg == 0) & covered).sum() > 50          # the neck shows below the chin
    with_le = sem_mask(t, t.mesh, cam, seg, band_px=2.0, exclude=())
    without = sem_mask(t, t.mesh, cam, seg, band_px=2.0, exclude=(), edges="no_label")
    dropped = with_le & ~without
    assert not (without & ~with_le).any() and dropped.sum() > 10
    assert np.array_equal(without, with_le & ~label_edge_band(seg, covered, 3.0))
    # the dropped pixels touch the neck or the scalp (label edges): the chin line and the top
    rows = np.nonzero(dropped)[0]
    assert (rows > 80).sum() > 10 and (rows < 20).sum() > 10
    kept_contour = without & ~np.roll(covered, 1, 1) | without & ~np.roll(covered, -1, 1)
    assert kept_contour.sum() > 20                    # the cheeks' outline against empty space stays
    contour = sem_mask(t, t.mesh, cam, seg, band_px=2.0, exclude=(), edges="contour")
    assert np.array_equal(contour, without & ~inner_edge_band(seg, 3.0))
    nose = seg == 2
    assert nose.any() and not (contour & nose).any()  # no sample on the nose outline...
    assert (contour & kept_contour).sum() == (without & kept_contour).sum()   # ...the contour stays
    with pytest.raises(ValueError, match="edges must be one of"):
        sem_mask(t, t.mesh, cam, seg, edges="silhouette")


def test_inner_edge_band():
    from mitsuface.refine_geometry import inner_edge_band
    seg = np.zeros((20, 20), np.int32)
    seg[4:16, 4:16] = 1
    seg[8:12, 8:12] = 2                     # a nose inside the skin
    b = inner_edge_band(seg, 1.0)
    assert b[8, 8] and b[7, 9] and b[10, 12]  # both sides of the 1|2 boundary
    assert not b[4, 10] and not b[5, 5] and not b[0, 0]   # the outer outline is no inner edge
    assert not inner_edge_band(np.ones((5, 5), np.int32), 2.0).any()


def test_contour_normal_flow_keeps_only_the_motion_across_the_silhouette():
    """A disc silhouette (radius 30 px) and three flows at its boundary band: a radial one (an
    expansion: across the contour) is kept, a tangential one (a rotation: along it) is removed,
    and a translation (a, b) becomes ((a, b)·n) n with n the outward normal (cos θ, sin θ);
    errors, 95th percentile over the band, within 10 % of the flow's size."""
    from mitsuface.refine_geometry import contour_normal_flow
    H = W = 96
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float64)
    dx, dy = xx - 47.5, yy - 47.5
    r = np.hypot(dx, dy)
    seg = (r < 30).astype(np.int32) * 3
    band = (r > 27.5) & (r < 30)                      # inside, within ~2 px of the contour
    n = np.dstack([dx / r, dy / r])
    radial = (1.5 * n).astype(np.float32)
    tangential = (1.5 * np.dstack([-n[..., 1], n[..., 0]])).astype(np.float32)
    shift = np.zeros((H, W, 2), np.float32)
    shift[..., 0], shift[..., 1] = 2.0, -1.0
    out = contour_normal_flow(radial, seg)
    assert np.median(np.linalg.norm(out[band] - radial[band], axis=1)) < 0.05
    assert np.percentile(np.linalg.norm(out[band] - radial[band], axis=1), 95) < 0.15
    out = contour_normal_flow(tangential, seg)
    assert np.percentile(np.linalg.norm(out[band], axis=1), 95) < 0.15   # of 1.5 px
    out = contour_normal_flow(shift, seg)
    want = np.sum(shift * n, axis=2, keepdims=True) * n
    # 95 % within 10 % of |(a, b)| (the normal of a rasterized disc is a few degrees off)
    assert np.percentile(np.linalg.norm(out[band] - want[band], axis=1), 95) < 0.1 * np.hypot(2.0, 1.0)
    with pytest.raises(ValueError, match="contour_normal_flow"):
        contour_normal_flow(shift[:10], seg)


def test_contour_distance_flow_sends_the_render_silhouette_onto_the_photos():
    """Render silhouette a disc of radius 30 px; photo silhouettes (a) a concentric disc of radius
    33 px: a sample d px inside the render's contour is sent d px inside the photo's (|x + f −
    c| = |x − c| + 3, along the radius); (b) the render disc shifted by (2, −1) px: f = the
    shift's component along the normal. Errors, 95th percentile over the 2-px band, within 10 %
    of the offset; where render and photo agree the flow vanishes."""
    from mitsuface.refine_geometry import contour_distance_flow
    H = W = 96
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float64)
    dx, dy = xx - 47.5, yy - 47.5
    r = np.hypot(dx, dy)
    render = (r < 30).astype(np.int32) * 3
    band = (r > 27.5) & (r < 30)
    n = np.dstack([dx / r, dy / r])
    out = contour_distance_flow((r < 33).astype(np.int32), render)
    assert np.percentile(np.linalg.norm(out[band] - 3.0 * n[band], axis=1), 95) < 0.3
    shifted = (np.hypot(xx - 49.5, yy - 46.5) < 30).astype(np.int32) * 2
    out = contour_distance_flow(shifted, render)
    shift = np.array([2.0, -1.0])
    want = np.sum(shift * n, axis=2, keepdims=True) * n
    assert np.percentile(np.linalg.norm(out[band] - want[band], axis=1), 95) < 0.1 * np.hypot(2.0, 1.0) + 0.1
    assert np.abs(contour_distance_flow(render, render)[band]).max() < 1e-5
    with pytest.raises(ValueError, match="contour_distance_flow"):
        contour_distance_flow(render[:10], render)


def test_contour_flow_gate_drops_samples_the_flow_carries_past_the_photo_silhouette():
    """Photo silhouette a disc of radius 33 px, render disc 30 px, flow = the true radial 3 px
    everywhere except a 20° wedge where it is 9 px along the contour (tangential): the band keeps
    every sample outside the wedge and none inside it."""
    from mitsuface.refine_geometry import contour_flow_gate
    H = W = 96
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float64)
    dx, dy = xx - 47.5, yy - 47.5
    r = np.hypot(dx, dy)
    band = (r > 27.5) & (r < 30)
    n = np.dstack([dx / r, dy / r])
    flow = (3.0 * n).astype(np.float32)
    wedge = np.abs(np.degrees(np.arctan2(dy, dx))) < 10
    flow[wedge] = 9.0 * np.dstack([-n[..., 1], n[..., 0]])[wedge]
    keep = contour_flow_gate(flow, (r < 33).astype(np.int32))
    assert keep[band & ~wedge].all() and not keep[band & wedge].any()
    with pytest.raises(ValueError, match="contour_flow_gate"):
        contour_flow_gate(flow[:10], (r < 33).astype(np.int32))



# ------------------------------------------------------------------------------ joint camera refinement
def _rigid_offset_q(cam, deg=(0.6, -0.9, 0.4), mm=(3.0, -2.0, 6.0)):
    """The q (px units, refine_geometry.camera_correction) of a known rigid offset."""
    from mitsuface.refine_geometry import camera_scales
    s_w, s_t = camera_scales(cam)
    return np.concatenate([np.radians(deg) / s_w, 1e-3 * np.asarray(mm) / s_t])


def test_camera_correction_matches_numpy_and_composes_like_a_camera():
    """Dr.Jit ΔR(q) (series) = numpy ΔR(q) (exact); project_dr with q = the corrected camera's
    numpy projection; the L_photo point transform is the inverse of the correction."""
    from mitsuface.refine_geometry import (_world_points_for_camera, camera_correction,
                                           corrected_camera, project_dr)
    mi = mitsuba()
    mesh, cam, smp = _sem_setup()
    q = _rigid_offset_q(cam, deg=(4.0, -7.0, 3.0), mm=(10.0, -5.0, 20.0))
    R_np, t_np = camera_correction(q, cam)
    R_dr, t_dr = camera_correction(_f(q), cam)
    assert np.abs(np.array([[float(x[0]) for x in row] for row in R_dr]) - R_np).max() < 1e-6
    assert np.abs(np.array([float(x[0]) for x in t_dr]) - t_np).max() < 1e-7
    assert np.abs(R_np @ R_np.T - np.eye(3)).max() < 1e-12
    assert abs(np.degrees(np.arccos((np.trace(R_np) - 1) / 2)) - np.linalg.norm([4, 7, 3])) < 1e-6
    c2 = corrected_camera(cam, q)
    P = mesh.vertices.astype(np.float64)
    u, v = project_dr(mi.Point3f(*(_f(P[:, i]) for i in range(3))), cam, _f(q))
    uv = np.stack([np.array(u), np.array(v)], 1)
    assert np.abs(uv - c2.project(P)).max() < 1e-3
    assert np.abs(c2.project(P) - cam.project(P)).max() > 5  # the offset is visible
    X = _world_points_for_camera(mi.Point3f(*(_f(P[:, i]) for i in range(3))), cam, _f(q))
    X = np.stack([np.array(X.x), np.array(X.y), np.array(X.z)], 1)
    assert np.abs(cam.project(X) - c2.project(P)).max() < 1e-3


def test_L_sem_camera_gradient_matches_finite_differences():
    """d L_sem / d q (the 6 camera parameters, px units) by Dr.Jit AD vs central differences."""
    import drjit as dr
    from mitsuface.refine_geometry import L_sem
    mesh, cam, smp = _sem_setup()
    rng = np.random.default_rng(3)
    tgt = smp.pixel + rng.normal(0, 1.5, smp.pixel.shape)
    v = _f(mesh.vertices)
    q0 = rng.normal(0, 1.0, 6)
    for i in range(6):
        d = np.zeros(6)
        d[i] = 1.0
        q = _f(q0)
        dr.enable_grad(q)
        dr.backward(L_sem(v, mesh.faces, smp, cam, tgt, q))
        ad = float(np.dot(np.array(dr.grad(q), np.float64), d))
        h = 1e-2
        fd = (float(L_sem(v, mesh.faces, smp, cam, tgt, _f(q0 + h * d))[0])
              - float(L_sem(v, mesh.faces, smp, cam, tgt, _f(q0 - h * d))[0])) / (2 * h)
        assert abs(ad - fd) < 1e-2 * abs(fd) + 1e-4, (i, ad, fd)
        assert abs(fd) > 1e-2, (i, fd)  # every parameter moves the projections


def _perturbed_camera_toy(q_true):
    """Truth geometry = the start mesh (a sphere), four views; view 2's camera is off by the
    known rigid offset q_true: its sample points come from the wrong camera and its flow is the
    true camera's projection of them minus their pixel (an oracle L_sem)."""
    from mitsuface.refine_geometry import RefineView, corrected_camera, sample_points
    mesh = uv_sphere(16, 20, 0.1)
    views, truth_cams = [], []
    for k, yaw in enumerate((0, 70, -70, 180)):
        true_cam = Camera.orbit(yaw, 15, 0.45, fov_deg=35, width=64, height=64)
        cam = corrected_camera(true_cam, q_true) if k == 2 else true_cam
        smp = sample_points(mesh, cam)
        flow = np.zeros((64, 64, 2), np.float32)
        flow[smp.pixel[:, 1].astype(int), smp.pixel[:, 0].astype(int)] = \
            _projections(mesh.vertices, mesh.faces, smp, true_cam) - smp.pixel
        views.append(RefineView(np.zeros((4, 4, 3), np.float32), cam, np.zeros((64, 64, 3), np.float32),
                                np.ones((64, 64), bool), flow=flow))
        truth_cams.append(true_cam)
    return mesh, views, truth_cams


def test_joint_camera_refinement_recovers_a_known_rigid_offset():
    """The perturbed view's pose error (median / p95 reprojection distance of the mesh vertices
    vs the true camera) falls by ≥ 80 % / 70 % with camera_lr > 0; with camera_lr = 0 the cameras
    come back unchanged and the geometry absorbs the offset instead. (The rotation angle falls
    less: an orbit about the head centre, ω_y with −τ_x in px units, moves a 0.1 m sphere's
    surface points by ~0.2 px per 0.6° at 64 px, so it is weakly determined; measured 1.15° →
    0.73° with 150 steps while the reprojection error goes 1.79 → 0.21 px.)"""
    from mitsuface.refine_geometry import Weights, camera_error, refine_views
    cam0 = Camera.orbit(-70, 15, 0.45, fov_deg=35, width=64, height=64)
    q_true = _rigid_offset_q(cam0)
    mesh, views, truth_cams = _perturbed_camera_toy(q_true)
    P = mesh.vertices.astype(np.float64)
    before = camera_error(views[2].camera, truth_cams[2], P)
    assert before["median_px"] > 1.5 and before["rotation_deg"] > 0.8, before
    w = Weights(photo=0.0, sem=1.0, edge=1.0, laplace=10.0, lr=1e-3, largesteps=10.0)
    off = refine_views(mesh, views, 150, w)
    assert off.camera_q is not None and not off.camera_q.any()
    assert all(c is vw.camera for c, vw in zip(off.cameras, views))
    assert "L_camera" not in off.history
    from dataclasses import replace
    on = refine_views(mesh, views, 150, replace(w, camera_lr=0.05))
    after = camera_error(on.cameras[2], truth_cams[2], P)
    assert after["median_px"] < 0.2 * before["median_px"], (before, after)
    assert after["p95_px"] < 0.3 * before["p95_px"], (before, after)
    assert after["rotation_deg"] < before["rotation_deg"], (before, after)
    assert not on.camera_q[0].any()  # view 0 holds the gauge
    for k in (1, 3):  # the correct cameras stay put
        assert camera_error(on.cameras[k], truth_cams[k], P)["median_px"] < 0.3
    move = lambda r: float(np.linalg.norm(r.mesh.vertices - mesh.vertices, axis=1).mean())  # noqa: E731
    assert move(on) < 0.5 * move(off), (move(on), move(off))  # the geometry is the truth
    assert on.history["L_sem"][-1] < 0.5 * off.history["L_sem"][-1]
    assert len(on.history["L_camera"]) == 150


def test_camera_warmup_moves_only_the_cameras():
    from mitsuface.refine_geometry import Weights, camera_error, refine_views
    q_true = _rigid_offset_q(Camera.orbit(-70, 15, 0.45, fov_deg=35, width=64, height=64))
    mesh, views, truth_cams = _perturbed_camera_toy(q_true)
    P = mesh.vertices.astype(np.float64)
    w = Weights(photo=0.0, sem=1.0, lr=1e-3, largesteps=10.0, camera_lr=0.05, camera_warmup=40)
    warm = refine_views(mesh, views, 40, w)
    start = refine_views(mesh, views, 0, w).mesh.vertices  # v⁰ through the Large Steps round trip
    # not bit-equal: in the fresh-clone suite of 2026-12-22, with benchmarks on the same cores,
    # the two round trips differed by ~1e-9 m (alone they match; cause not established);
    # 1e-7 m is still 100× below the > 1e-5 m the vertices move by after the warm-up (below)
    assert np.abs(warm.mesh.vertices - start).max() < 1e-7
    assert (camera_error(warm.cameras[2], truth_cams[2], P)["median_px"]
            < 0.5 * camera_error(views[2].camera, truth_cams[2], P)["median_px"])
    more = refine_views(mesh, views, 45, w)  # after the warm-up the vertices move again
    assert np.abs(more.mesh.vertices - start).max() > 1e-5


def test_refine_views_camera_arguments_are_checked():
    from mitsuface.refine_geometry import Weights, refine_views
    mesh, views, _ = _perturbed_camera_toy(np.zeros(6))
    with pytest.raises(ValueError, match="camera_fixed 4 is not a view index"):
        refine_views(mesh, views, 1, Weights(photo=0.0, camera_lr=0.1), camera_fixed=4)
    with pytest.raises(ValueError, match="camera_lr and camera_prior"):
        refine_views(mesh, views, 1, Weights(photo=0.0, camera_lr=-1.0))
    with pytest.raises(ValueError, match="camera_warmup must be >= 0"):
        refine_views(mesh, views, 1, Weights(photo=0.0, camera_lr=0.1, camera_warmup=-1))


def test_L_xview_gradient_matches_finite_differences():
    """L_xview (cross-view point-to-plane term) vs central differences, and its value vs numpy."""
    from mitsuface.refine_geometry import L_xview
    mesh, cam, smp = _sem_setup()
    rng = np.random.default_rng(2)
    V = mesh.vertices.astype(np.float64)
    J = len(smp.face)
    P = np.einsum("jc,jcd->jd", smp.bary.astype(np.float64), V[mesh.faces[smp.face]])
    n = rng.standard_normal((J, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    X = P + 0.001 * rng.standard_normal((J, 3))
    s = rng.uniform(1000, 2000, J)
    v = V + 0.002 * rng.standard_normal(V.shape)
    d = rng.standard_normal(V.shape)
    fn = lambda x: L_xview(x, mesh.faces, smp, X, n, s)  # noqa: E731
    ad, fd = _ad_and_fd(fn, v, d)
    assert abs(ad - fd) < 1e-2 * abs(fd), (ad, fd)
    Pv = np.einsum("jc,jcd->jd", smp.bary.astype(np.float64), v[mesh.faces[smp.face]])
    ref = np.mean((s * ((Pv - X) * n).sum(1)) ** 2)
    assert abs(float(fn(_f(v))[0]) - ref) < 1e-3 * ref


def test_lr_multiplier_schedule_and_checks():
    from mitsuface.refine_geometry import lr_multiplier
    m = [lr_multiplier(i, 101, 0.1, 0.5) for i in range(101)]
    assert m[:51] == [1.0] * 51 and abs(m[-1] - 0.1) < 1e-12 and abs(m[75] - 0.55) < 1e-12
    assert all(a >= b for a, b in zip(m, m[1:]))
    assert [lr_multiplier(i, 10) for i in range(10)] == [1.0] * 10
    for bad in ((0.0, 0.5), (1.5, 0.5), (0.1, 1.0), (0.1, -0.1)):
        with pytest.raises(ValueError, match="lr_multiplier"):
            lr_multiplier(0, 10, *bad)


def test_lr_decay_lets_adam_settle_where_a_constant_step_wanders():
    """Regularizers only, pulled back towards the rest shape (deterministic, no render): with a
    step too large for a constant-lr Adam to settle, a cosine decay to 0.1× over the second half
    ends at less than half the constant run's final energy and below its best iterate."""
    from mitsuface.refine_geometry import Weights, refine_views
    mesh, views, _ = _two_view_toy()
    V = mesh.vertices.astype(np.float64)
    bumped = mesh.with_vertices((V * (1.0 + 0.15 * np.clip(V[:, 2:3], 0, None) / 0.1)).astype(np.float32))
    E = {}
    for final in (1.0, 0.1):
        w = Weights(photo=0.0, sem=0.0, edge=1.0, laplace=10.0, lr=5e-3, lr_final=final)
        h = refine_views(bumped, views, 60, w, rest=mesh).history
        E[final] = [a + 10 * b for a, b in zip(h["L_edge"], h["L_laplace"])]
    assert E[1.0][0] == E[0.1][0]
    assert E[0.1][-1] < 0.5 * E[1.0][-1] and E[0.1][-1] < min(E[1.0]), (E[0.1][-1], E[1.0][-1], min(E[1.0]))
