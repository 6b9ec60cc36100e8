"""Render path: determinism, UV orientation, ray-cast AOVs, bad input, fresh-process render,
and vertex-position gradients against central finite differences (see docs/gradients.md)."""
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from meshes_for_tests import checker, quad, uv_sphere
from mitsuface.camera import Camera
from mitsuface.errors import InputError
from mitsuface.imageio import load_image, save_exr, save_png
from mitsuface.render import GRADIENT_INTEGRATOR, raycast, render
from mitsuface.types import LightingSH

REPO = Path(__file__).resolve().parent.parent


def test_same_seed_identical_bytes_other_seed_differs():
    cam = Camera.orbit(15, 5, 0.5, width=32, height=32)
    args = (uv_sphere(), checker(32, 4), cam, "ambient")
    a, b = render(*args, spp=8, seed=3), render(*args, spp=8, seed=3)
    assert a.shape == (32, 32, 3) and a.dtype == np.float32
    assert a.tobytes() == b.tobytes()
    assert render(*args, spp=8, seed=4).tobytes() != a.tobytes()


def test_texture_top_row_appears_at_the_top():
    """OBJ UV (v up) + texture top row first → the top of the quad shows texture row 0."""
    tex = np.zeros((8, 8, 3), np.float32)
    tex[:4] = (1, 0, 0)
    tex[4:] = (0, 1, 0)
    cam = Camera.orbit(0, 0, 0.5, fov_deg=30, width=32, height=32)
    (ut, vt), (ub, vb) = np.round(cam.project(np.array([[0, 0.05, 0], [0, -0.05, 0]]))).astype(int)
    img = render(quad(0.2), tex, cam, "ambient", spp=16)
    assert img[vt, ut, 0] > 0.5 and img[vt, ut, 1] < 0.05
    assert img[vb, ub, 1] > 0.5 and img[vb, ub, 0] < 0.05


def test_raycast_aovs_consistent():
    mesh = uv_sphere(10, 12, 0.1)
    cam = Camera.orbit(30, 10, 0.5, width=40, height=30)
    a = raycast(mesh, cam)
    m = a["mask"]
    assert 200 < m.sum() < m.size
    f, b = a["face_id"][m], a["bary"][m]
    assert f.min() >= 0 and np.allclose(b.sum(1), 1, atol=1e-5)
    rec = np.einsum("nk,nkd->nd", b, mesh.vertices[mesh.faces[f]])
    assert np.abs(rec - a["position"][m]).max() < 1e-5
    # positions re-project to their own pixel centres; depth is the camera-frame z
    v, u = np.nonzero(m)
    assert np.abs(cam.project(a["position"][m]) - np.stack([u, v], 1)).max() < 1e-3
    assert np.allclose(a["depth"][m], cam.to_camera(a["position"][m])[:, 2], atol=1e-5)
    assert np.all(a["face_id"][~m] == -1) and np.all(np.isinf(a["depth"][~m]))


def test_hdr_envmap_file_and_array_lighting(tmp_path):
    from mitsuface.envmap import default_envmap
    env = default_envmap(16)
    path = save_exr(tmp_path / "env.exr", env)
    cam = Camera.orbit(0, 0, 0.5, width=16, height=16)
    a = render(uv_sphere(), checker(16, 2), cam, path, spp=4)
    b = render(uv_sphere(), checker(16, 2), cam, env, spp=4)
    assert np.abs(a - b).max() < 1e-5 and a.mean() > 0


def test_bad_lighting_and_images(tmp_path):
    cam = Camera.orbit(0, 0, 0.5, width=8, height=8)
    empty = tmp_path / "empty.exr"
    empty.write_bytes(b"")
    with pytest.raises(InputError, match="empty.exr' is empty"):
        render(uv_sphere(), checker(8, 2), cam, empty)
    junk = tmp_path / "junk.png"
    junk.write_bytes(b"not a png")
    with pytest.raises(InputError, match="junk.png' is corrupt"):
        load_image(junk)
    with pytest.raises(InputError, match="does not exist"):
        load_image(tmp_path / "missing.jpg")
    with pytest.raises(TypeError, match="lighting must be"):
        render(uv_sphere(), checker(8, 2), cam, 3.0)
    with pytest.raises(ValueError, match=r"albedo, got \(8, 8\)"):
        render(uv_sphere(), np.zeros((8, 8)), cam)


def test_png_exr_round_trip_and_atomic_overwrite(tmp_path):
    img = np.random.default_rng(0).uniform(0, 1, (6, 5, 3)).astype(np.float32)
    assert np.array_equal(load_image(save_exr(tmp_path / "a.exr", img)), img)
    p = save_png(tmp_path / "a.png", img)
    assert np.abs(load_image(p) - img).max() < 0.01
    with pytest.raises(ValueError):
        save_png(p, np.zeros((3, 3, 2)))
    assert np.abs(load_image(p) - img).max() < 0.01  # failed write left the old file intact
    assert sorted(x.name for x in tmp_path.iterdir()) == ["a.exr", "a.png"]


def test_textured_render_in_fresh_process(tmp_path):
    """A textured UV mesh rendered in a new interpreter exits 0: proves the libLLVM choice."""
    code = f"""
import sys; sys.path.insert(0, {str(REPO / 'tests')!r})
import numpy as np
from meshes_for_tests import uv_sphere, checker
from mitsuface.camera import Camera
from mitsuface.render import render
from mitsuface.types import LightingSH
c = np.zeros((9, 3), np.float32); c[0] = 2.0; c[1] = -0.8
img = render(uv_sphere(12, 16, 0.1), checker(64, 8), Camera.orbit(20, 10, 0.5, width=48, height=48),
             LightingSH(c), spp=16)
assert img.shape == (48, 48, 3) and np.isfinite(img).all() and img.std() > 0.01
print("ok", float(img.mean()))
"""
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stdout.startswith("ok")


# ---------------------------------------------------------------- gradients
def _gradient_setup():
    from mitsuface.backend import mitsuba
    from mitsuface.scene import build_head_scene
    from mitsuface.sh import sh_basis

    mi = mitsuba()
    mesh = uv_sphere(10, 11, 0.1)  # 198 triangles, UV seam at the back (-Z)
    # camera behind the sphere: both the silhouette and the UV seam (a texture discontinuity) are seen
    cam = Camera.orbit(160, 10, 0.45, fov_deg=40, width=48, height=48)
    c = np.zeros((9, 3))
    c[0] = 0.8
    c += 1.5 * sh_basis(np.array([[0.5, 0.6, 0.6]]))[0][:, None]
    scene = build_head_scene(mesh, checker(64, 8), cam, LightingSH(c.astype(np.float32)), spp=64)
    params = mi.traverse(scene)
    index, _, _ = mesh.split_for_render()
    V = mesh.vertices
    delta = np.stack([0.3 * V[:, 1] + 0.2 * V[:, 0], -0.3 * V[:, 0] + 0.1 * V[:, 1], 0.25 * V[:, 2]], 1) / 0.1
    delta += 0.3 * np.sin(20 * V[:, [1, 2, 0]])
    return mi, scene, params, delta[index].astype(np.float32)


def _fd_image(mi, scene, params, delta, h=2e-3, spp=2048):
    key = "head.vertex_positions"
    P0 = np.array(params[key])
    out = []
    for s in (+1, -1):
        params[key] = mi.Float(P0 + s * h * delta.ravel())
        params.update()
        out.append(np.array(mi.render(scene, params, seed=0, spp=spp), np.float64))
    params[key] = mi.Float(P0)
    params.update()
    return (out[0] - out[1]) / (2 * h)


def _ad_image(mi, scene, params, delta, integrator, spp, seed=1):
    import drjit as dr
    from mitsuface.scene import make_integrator
    key = "head.vertex_positions"
    pos = mi.Float(np.array(params[key]))
    dr.enable_grad(pos)
    params[key] = pos
    params.update()
    dr.set_grad(pos, mi.Float(delta.ravel()))
    img = mi.render(scene, params, seed=seed, spp=spp, integrator=make_integrator(integrator))
    dr.forward_to(img)
    g = np.array(dr.grad(img), np.float64)
    dr.disable_grad(pos)
    return g, pos, img


def test_vertex_gradient_matches_finite_differences():
    """Forward- and reverse-mode directional derivative of the render path vs central FD."""
    import drjit as dr
    mi, scene, params, delta = _gradient_setup()
    fd = _fd_image(mi, scene, params, delta)
    ad, _, _ = _ad_image(mi, scene, params, delta, GRADIENT_INTEGRATOR, spp=512)
    cos = np.sum(ad * fd) / (np.linalg.norm(ad) * np.linalg.norm(fd))
    rel = abs(ad.sum() - fd.sum()) / abs(fd.sum())
    assert cos > 0.95 and rel < 0.10, (cos, rel)
    # reverse mode gives the same directional derivative <dJ/dP, delta> for J = sum(image)
    key = "head.vertex_positions"
    pos = mi.Float(np.array(params[key]))
    dr.enable_grad(pos)
    params[key] = pos
    params.update()
    from mitsuface.scene import make_integrator
    img = mi.render(scene, params, seed=1, spp=512, integrator=make_integrator(GRADIENT_INTEGRATOR))
    dr.backward(dr.sum(img, axis=None))
    rev = float(np.dot(np.array(dr.grad(pos)), delta.ravel()))
    assert abs(rev - fd.sum()) / abs(fd.sum()) < 0.10, (rev, fd.sum())


def test_non_projective_integrator_misses_silhouette_gradients():
    """The test above could fail: plain ``prb`` (no boundary term) is measurably wrong here."""
    mi, scene, params, delta = _gradient_setup()
    fd = _fd_image(mi, scene, params, delta, spp=512)
    ad, _, _ = _ad_image(mi, scene, params, delta, "prb", spp=128)
    cos = np.sum(ad * fd) / (np.linalg.norm(ad) * np.linalg.norm(fd))
    assert cos < 0.9, cos


def test_cached_refine_render_equals_a_freshly_loaded_scene():
    """scene.render_refine reuses one loaded scene per mesh and image size and only sets the
    texture and camera: every render equals mi.render of a freshly built refine scene, across
    new cameras (other yaw, other principal point), a texture of another size, and a moved mesh
    (not served the old geometry)."""
    from mitsuface.backend import mitsuba
    from mitsuface.scene import build_refine_scene, render_refine
    mi = mitsuba()
    sphere = uv_sphere(10, 12, 0.1)
    moved = sphere.with_vertices(sphere.vertices * np.float32(1.2))
    c0 = Camera.orbit(10, 5, 0.5, width=40, height=32)
    c1 = Camera.orbit(-35, 0, 0.45, width=40, height=32)
    c2 = Camera(c1.K + np.array([[0, 0, 3.0], [0, 0, -2.0], [0, 0, 0]]), 40, 32, c1.R, c1.t)
    cases = [(sphere, checker(32, 4), c0), (sphere, checker(32, 4), c1),
             (sphere, checker(16, 2), c2), (moved, checker(16, 2), c2),
             (sphere, checker(32, 8), Camera.orbit(0, 0, 0.5, width=24, height=24))]
    for mesh, tex, cam in cases:
        want = np.asarray(mi.render(build_refine_scene(mesh, tex, cam, spp=4), seed=2, spp=4))[..., :3]
        got = render_refine(mesh, tex, cam, spp=4, seed=2)
        assert got.shape == want.shape and np.array_equal(got, want)
    assert not np.array_equal(render_refine(moved, checker(16, 2), c2, 4, 2),
                              render_refine(sphere, checker(16, 2), c2, 4, 2))
    # and it is one scene: another camera and texture of the same mesh and size load nothing
    from mitsuface import scene as sc
    key = (sc.mesh_key(sphere), 40, 32)
    loaded = sc._REFINE_RENDER_SCENES.items[key]
    render_refine(sphere, checker(32, 4), c0, 4, 2)
    assert sc._REFINE_RENDER_SCENES.items[key] is loaded


def test_cached_geometry_scene_follows_the_mesh():
    """raycast reuses the geometry scene of an unchanged mesh; a mesh with moved vertices gets
    its own (its hits lie on the moved surface)."""
    mesh = uv_sphere(10, 12, 0.1)
    cam = Camera.orbit(0, 0, 0.5, width=32, height=32)
    a = raycast(mesh, cam)
    big = mesh.with_vertices(mesh.vertices * np.float32(1.5))
    b = raycast(big, cam)
    assert b["mask"].sum() > 1.5 * a["mask"].sum()
    assert np.array_equal(raycast(mesh, cam)["mask"], a["mask"])
    from mitsuface.scene import build_geometry_scene
    assert build_geometry_scene(mesh) is build_geometry_scene(mesh)
    assert build_geometry_scene(big) is not build_geometry_scene(mesh)


def test_import_sets_single_threaded_blas_unless_the_user_chose():
    """import mitsuface: numpy's and scipy's OpenBLAS run one thread (their threads only compete
    with Dr.Jit's on a 2-core machine), whether numpy was imported before or after it; a value
    the user set is kept."""
    probe = ("import os, scipy.linalg; from threadpoolctl import threadpool_info; "
             "print(os.environ.get('OPENBLAS_NUM_THREADS'), "
             "sorted({i['num_threads'] for i in threadpool_info() if i['user_api'] == 'blas'}))")
    env = {k: v for k, v in os.environ.items() if k not in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS")}

    def run(code, **extra):
        return subprocess.run([sys.executable, "-c", code + "; " + probe], env={**env, **extra},
                              capture_output=True, text=True, check=True, cwd=REPO).stdout.strip()
    assert run("import mitsuface, numpy") == "1 [1]"
    assert run("import numpy, mitsuface") == "1 [1]"
    assert run("import numpy, mitsuface", OPENBLAS_NUM_THREADS="2").startswith("2 ")  # kept


# ---------------------------------------------------------------- JIT target
_TARGET_RENDER = f"""
import sys, hashlib; sys.path.insert(0, {str(REPO / 'tests')!r})
from meshes_for_tests import uv_sphere, checker
from mitsuface.backend import jit_target
from mitsuface.camera import Camera
from mitsuface.render import render
img = render(uv_sphere(12, 16, 0.1), checker(64, 8), Camera.orbit(20, 10, 0.5, width=48, height=48),
             "ambient", spp=16)
t = jit_target()
print(t["cpu"], t["vector_width"], hashlib.sha1(img.tobytes()).hexdigest())
"""


def _render_with_target(tmp_path, target):
    (tmp_path / target).mkdir(parents=True)
    env = dict(os.environ, MITSUFACE_JIT_TARGET=target, HOME=str(tmp_path / target))  # own kernel cache
    r = subprocess.run([sys.executable, "-c", _TARGET_RENDER], capture_output=True, text=True,
                       timeout=120, cwd=tmp_path, env=env)
    return r


def test_pinned_jit_target_compiles_8_wide_and_renders_the_same_bytes_again(tmp_path):
    import platform
    flags = Path("/proc/cpuinfo").read_text() if Path("/proc/cpuinfo").exists() else ""
    if platform.machine() != "x86_64" or " avx2" not in flags or " fma" not in flags:
        pytest.skip("x86-64-v3 needs an x86-64 CPU with AVX2 and FMA")
    runs = [_render_with_target(tmp_path / str(i), "x86-64-v3") for i in range(2)]
    for r in runs:
        assert r.returncode == 0, r.stderr[-2000:]
    (cpu, width, digest), (_, _, digest2) = (r.stdout.split() for r in runs)
    assert (cpu, width) == ("haswell", "8")
    assert digest == digest2


def test_unknown_jit_target_is_a_one_line_setup_error(tmp_path):
    from mitsuface.backend import set_jit_target
    from mitsuface.errors import SetupError
    with pytest.raises(SetupError, match="MITSUFACE_JIT_TARGET='avx9'"):
        set_jit_target("avx9")
    r = _render_with_target(tmp_path, "avx9")
    assert r.returncode != 0 and "unknown target" in r.stderr


def test_pinned_jit_target_on_a_cpu_without_avx2_is_refused_not_run(monkeypatch):
    import mitsuface.backend as backend
    from mitsuface.errors import SetupError
    monkeypatch.setattr(backend, "cpu_info", lambda field: "sse2 sse4_2 avx" if field == "flags" else None)
    with pytest.raises(SetupError, match="lacks avx2, fma"):
        backend.set_jit_target("x86-64-v3")
