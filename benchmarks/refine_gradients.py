"""Vertex-position gradients and cost of the surrogate-texture scene (scenes/refine_geometry.xml).

FD check on a textured UV sphere (198 triangles, 64² checker, 64×64 image) for two perturbations:
``interior`` (tangential motion of front-facing vertices only: the derivative comes only through
the texture lookup / UV motion) and ``silhouette`` (radial motion of vertices near the contour),
for each integrator; then forward+backward timing at 256², spp 8 on the MakeHuman template.
Writes benchmarks/results/refine_gradients.json. ``python benchmarks/refine_gradients.py``.
"""
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))
from meshes_for_tests import checker, uv_sphere  # noqa: E402

from mitsuface.backend import mitsuba  # noqa: E402
from mitsuface.camera import Camera  # noqa: E402
from mitsuface.scene import build_head_scene, build_refine_scene, make_integrator  # noqa: E402

INTEGRATORS = ("direct", "prb", "direct_projective", "prb_projective")
KEY = "head.vertex_positions"


def perturbations(mesh, cam):
    V = mesh.vertices.astype(np.float64)
    n = V / np.linalg.norm(V, axis=1, keepdims=True)
    to_cam = cam.center[None] - V
    to_cam = to_cam / np.linalg.norm(to_cam, axis=1, keepdims=True)
    c = np.einsum("ij,ij->i", n, to_cam)
    tang = np.cross(n, [0.0, 1.0, 0.3])
    tang += 0.5 * np.cross(n, tang)
    w_in = np.clip((c - 0.55) / 0.2, 0, 1)          # front-facing only (contour at c = 0)
    w_sil = np.clip(1 - np.abs(c) / 0.35, 0, 1)     # near the contour only
    return {"interior": tang * w_in[:, None], "silhouette": n * w_sil[:, None] * (1 + 0.5 * np.sin(20 * V[:, 1]))[:, None]}


def fd_image(mi, scene, params, delta, h=1e-3, spp=1024, seeds=(0, 1)):
    P0 = np.array(params[KEY])
    acc = 0
    for seed in seeds:
        out = []
        for s in (+1, -1):
            params[KEY] = mi.Float(P0 + s * h * delta.ravel())
            params.update()
            out.append(np.array(mi.render(scene, params, seed=seed, spp=spp), np.float64))
        acc = acc + (out[0] - out[1]) / (2 * h)
    params[KEY] = mi.Float(P0)
    params.update()
    return acc / len(seeds)


def ad_image(mi, scene, params, delta, integrator, spp=512, seeds=(3, 4)):
    import drjit as dr
    acc = 0
    for seed in seeds:
        pos = mi.Float(np.array(params[KEY]))
        dr.enable_grad(pos)
        params[KEY] = pos
        params.update()
        dr.set_grad(pos, mi.Float(delta.ravel()))
        img = mi.render(scene, params, seed=seed, spp=spp, integrator=integrator)
        dr.forward_to(img)
        acc = acc + np.array(dr.grad(img), np.float64)
        dr.disable_grad(pos)
        params[KEY] = mi.Float(np.array(params[KEY]))
        params.update()
    return acc / len(seeds)


def metrics(ad, fd):
    return {"cos": float(np.sum(ad * fd) / (np.linalg.norm(ad) * np.linalg.norm(fd) + 1e-30)),
            "relL2": float(np.linalg.norm(ad - fd) / np.linalg.norm(fd)),
            "rel_sum": float((ad.sum() - fd.sum()) / abs(fd.sum())),
            "fd_norm": float(np.linalg.norm(fd)), "ad_norm": float(np.linalg.norm(ad))}


def gradient_table(appearance="emitter", yaw=160.0):
    mi = mitsuba()
    mesh = uv_sphere(10, 11, 0.1)
    cam = Camera.orbit(yaw, 10, 0.45, fov_deg=40, width=64, height=64)
    tex = checker(64, 8)
    if appearance == "emitter":
        scene = build_refine_scene(mesh, tex, cam, spp=64)
    else:  # diffuse BSDF with reflectance T under a constant unit emitter (ambient L^a)
        scene = build_head_scene(mesh, tex, cam, "ambient", spp=64, max_depth=2)
    params = mi.traverse(scene)
    index, _, _ = mesh.split_for_render()
    res = {}
    for name, d in perturbations(mesh, cam).items():
        delta = d[index].astype(np.float32)
        fd = fd_image(mi, scene, params, delta)
        for integ in INTEGRATORS:
            depth = 1 if appearance == "emitter" else 2
            ad = ad_image(mi, scene, params, delta, make_integrator(integ, depth))
            res[f"{name}/{integ}"] = m = metrics(ad, fd)
            print(appearance, yaw, name, integ, {k: round(v, 3) for k, v in m.items()}, flush=True)
    return res


def timing(reps=3):
    import drjit as dr
    from mitsuface.template import load_template
    mi = mitsuba()
    t = load_template("makehuman")
    cam = Camera.orbit(0, 0, 0.6, fov_deg=30, width=256, height=256)
    scene = build_refine_scene(t.mesh, t.albedo, cam, spp=8)
    params = mi.traverse(scene)
    out = {}
    for integ in INTEGRATORS:
        I = make_integrator(integ, 1)
        ts = []
        for r in range(reps + 1):
            t0 = time.perf_counter()
            pos = mi.Float(np.array(params[KEY]))
            dr.enable_grad(pos)
            params[KEY] = pos
            params.update()
            img = mi.render(scene, params, seed=r, spp=8, integrator=I)
            loss = dr.mean(dr.square(img - 0.5), axis=None)
            dr.backward(loss)
            g = np.array(dr.grad(pos))
            ts.append(time.perf_counter() - t0)
        out[integ] = {"median_s": float(np.median(ts[1:])), "all_s": ts, "grad_nonzero": int((g != 0).sum())}
        print("timing", integ, out[integ], flush=True)
    return out


if __name__ == "__main__":
    # arguments: emitter@160 emitter@20 diffuse_ambient@160 timing  (appearance@camera yaw)
    what = sys.argv[1:] or ["emitter@160", "emitter@20", "diffuse_ambient@160", "timing"]
    res = {"mitsuba": mitsuba().__version__, "variant": mitsuba().variant(),
           "setup": "UV sphere 198 tris, checker 64², 64×64, FD h=1 mm 2×1024 spp, AD fwd 2×512 spp"}
    for w in what:
        a, _, y = w.partition("@")
        res[w] = timing() if w == "timing" else gradient_table(a, float(y or 160))
    Path("benchmarks/results").mkdir(exist_ok=True)
    name = "refine_gradients" + ("" if len(sys.argv) == 1 else "_" + "_".join(what).replace("@", ""))
    Path(f"benchmarks/results/{name}.json").write_text(json.dumps(res, indent=1))
