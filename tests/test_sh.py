"""SH lighting: basis = dr.sh_eval, round trip, envmap orientation (by rendering), Dr.Jit version."""
import numpy as np
import pytest

from mitsuface.envmap import direction_to_pixel, envmap_directions, envmap_solid_angles, pad_halo
from mitsuface.sh import envmap_to_sh, sh_basis, sh_to_envmap


def _mi():
    from mitsuface.backend import mitsuba
    return mitsuba()


def test_basis_matches_drjit_sh_eval():
    mi = _mi()
    import drjit as dr
    d = np.random.default_rng(0).standard_normal((20, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    ref = dr.sh_eval(mi.Vector3f(d.T.astype(np.float32)), 2)
    ref = np.stack([np.broadcast_to(np.array(x), (20,)) for x in ref], axis=1)
    assert np.abs(sh_basis(d) - ref).max() < 1e-5


def test_basis_orthonormal_under_envmap_quadrature():
    B = sh_basis(envmap_directions(64).reshape(-1, 3))
    W = envmap_solid_angles(64).reshape(-1, 1)
    assert np.abs(B.T @ (W * B) - np.eye(9)).max() < 2e-3


def test_round_trip_sh_envmap_sh():
    c = np.random.default_rng(1).standard_normal((9, 3)).astype(np.float32)
    back = envmap_to_sh(sh_to_envmap(c, 32))
    assert np.abs(back - c).max() / np.abs(c).max() < 1e-3


def test_envmap_to_sh_validates():
    with pytest.raises(ValueError, match=r"expected an \(H, W, 3\) environment map"):
        envmap_to_sh(np.zeros((4, 8)))


def test_envmap_pixel_directions_match_mitsuba_emitter():
    """Each pixel of a one-hot map is brightest exactly in the direction envmap_directions gives."""
    mi = _mi()
    import drjit as dr
    H, W = 8, 16
    d = envmap_directions(H).reshape(-1, 3)
    for (r, c) in [(2, 5), (4, 0), (6, 15), (3, 9)]:
        img = np.zeros((H, W, 3), np.float32)
        img[r, c] = 1.0
        em = mi.load_dict({"type": "envmap", "bitmap": mi.Bitmap(img)})
        si = dr.zeros(mi.SurfaceInteraction3f, len(d))
        si.wi = mi.Vector3f((-d).T.astype(np.float32))
        val = np.array(em.eval(si))[0]
        assert np.argmax(val) == r * W + c and abs(val.max() - 1) < 1e-4
        assert np.allclose(direction_to_pixel(d[[r * W + c]], H)[0], [r, c])


def test_unpadded_data_is_misread_padded_is_not():
    """envmap.data is (H, W + 2, 3); writing an unpadded map silently shifts it."""
    mi = _mi()
    import drjit as dr
    H, W = 8, 16
    env = sh_to_envmap(np.eye(9, 3) * 0 + _lobe((1.0, 0.2, 0.3)), H)
    env = np.maximum(env, 0)
    em = mi.load_dict({"type": "envmap", "bitmap": mi.Bitmap(np.ones((H, W, 3), np.float32))})
    params = mi.traverse(em)
    assert tuple(params["data"].shape) == (H, W + 2, 3)
    d = envmap_directions(H).reshape(-1, 3)
    si = dr.zeros(mi.SurfaceInteraction3f, len(d))
    si.wi = mi.Vector3f((-d).T.astype(np.float32))
    params["data"] = mi.TensorXf(pad_halo(env))
    params.update()
    assert np.abs(np.array(em.eval(si)).T - env.reshape(-1, 3)).max() < 1e-4
    params["data"] = mi.TensorXf(env)
    params.update()
    assert np.abs(np.array(em.eval(si)).T - env.reshape(-1, 3)).max() > 0.05


def _lobe(direction, strength=3.0, ambient=0.05):
    c = strength * sh_basis(np.array([direction], np.float64))[0][:, None].repeat(3, 1)
    c[0] += ambient / 0.2820948
    return c.astype(np.float32)


@pytest.mark.parametrize("direction,bright,dark", [((0, 1, 0), (0, 0.07, 0.07), (0, -0.07, 0.07)),
                                                   ((1, 0, 0), (0.07, 0, 0.07), (-0.07, 0, 0.07))])
def test_sh_lobe_lights_the_matching_side_of_a_sphere(direction, bright, dark):
    from meshes_for_tests import uv_sphere
    from mitsuface.camera import Camera
    from mitsuface.render import render
    from mitsuface.types import LightingSH

    cam = Camera.orbit(0, 0, 0.6, fov_deg=25, width=48, height=48)
    img = render(uv_sphere(12, 16, 0.1), np.full((4, 4, 3), 0.8, np.float32), cam,
                 LightingSH(_lobe(direction)), spp=32, max_depth=2)
    lum = img.mean(axis=2)
    (ub, vb), (ud, vd) = np.round(cam.project(np.array([bright, dark]))).astype(int)
    assert lum[vb, ub] > 3 * lum[vd, ud], (lum[vb, ub], lum[vd, ud])


def test_sh_to_envmap_dr_matches_numpy_and_is_differentiable():
    mi = _mi()
    import drjit as dr
    from mitsuface.sh import sh_to_envmap_dr
    c = np.random.default_rng(2).standard_normal((9, 3)).astype(np.float32)
    t = mi.TensorXf(c)
    dr.enable_grad(t)
    env = sh_to_envmap_dr(t, 16)
    assert np.abs(np.array(env) - sh_to_envmap(c, 16)).max() < 1e-5
    dr.backward(dr.sum(env, axis=None))
    # d(sum env)/dc_k = sum_pixels Y_k, identical for every channel
    B = sh_basis(envmap_directions(16).reshape(-1, 3)).sum(0)
    assert np.allclose(np.array(dr.grad(t)), B[:, None].repeat(3, 1), rtol=1e-4, atol=1e-3)


def test_plugin_writes_envmap_and_backpropagates_to_coeffs():
    import sys
    from pathlib import Path
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "plugins"))
    from mf_sh_envmap import MfSHEnvmap
    mi = _mi()
    import drjit as dr
    from meshes_for_tests import uv_sphere
    from mitsuface.camera import Camera
    from mitsuface.scene import build_head_scene
    from mitsuface.types import LightingSH

    c = _lobe((0, 1, 0))
    cam = Camera.orbit(0, 0, 0.6, fov_deg=25, width=24, height=24)
    scene = build_head_scene(uv_sphere(), np.full((4, 4, 3), 0.5, np.float32), cam, LightingSH(c), spp=8)
    params = mi.traverse(scene)
    ref = np.array(params["envmap.data"])
    light = MfSHEnvmap(c, height=32)
    found = {}
    light.traverse(type("CB", (), {"put": lambda self, k, v, f: found.setdefault(k, v)})())
    assert "coeffs" in found
    light.write(params)
    assert np.abs(np.array(params["envmap.data"]) - ref).max() < 1e-4  # same orientation and halo
    img = mi.render(scene, params, spp=8, seed=0)
    dr.backward(dr.mean(img, axis=None))
    g = np.array(dr.grad(light.coeffs))
    assert g[0].min() > 0  # more ambient SH → brighter image
