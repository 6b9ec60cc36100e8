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


@pytest.mark.parametrize("which", ["edge", "laplace"])
def test_regularizer_gradients_match_finite_differences(which):
    import drjit as dr
    mesh, V, e, ring, s = _setup()
    rng = np.random.default_rng(0)
    v = V + 0.004 * rng.standard_normal(V.shape)
    d = rng.standard_normal(V.shape)
    v0 = _f(V)
    fn = (lambda x: L_edge(x, v0, e, s)) if which == "edge" else (lambda x: L_laplace(x, v0, ring, s))
    x = _f(v)
    dr.enable_grad(x)
    dr.backward(fn(x))
    ad = float(np.dot(np.array(dr.grad(x), np.float64), d.ravel()))
    h = 1e-4
    fd = (float(fn(_f(v + h * d))[0]) - float(fn(_f(v - h * d))[0])) / (2 * h)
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
