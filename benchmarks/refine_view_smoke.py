"""Single-view refine_view on a synthetic subject (§4.4 smoke run), with scan-to-mesh before/after.

Photo I^R: the subject rendered by its truth camera (front view, ambient light, path tracer, black
background); surrogate texture T: that photo projected onto the *template* geometry
(project_photons); refine_view starts from the template. Mask: all pixels (the black background
matches the render's empty background, so silhouette mismatches count both ways).
``python benchmarks/refine_view_smoke.py [size] [iters]`` → benchmarks/results/refine_view_smoke.json
"""
import json
import sys
import time
from pathlib import Path

import numpy as np

from mitsuface.evaluate import evaluate_geometry
from mitsuface.project_photons import project_photons
from mitsuface.refine_geometry import Weights, photo_loss, refine_view
from mitsuface.render import render
from mitsuface.synth import coverage, make_subject, view_camera
from mitsuface.template import load_template


def run(size=128, iters=20, seed=1, texture_size=512, weights=Weights()):
    t = load_template("makehuman")
    subject = make_subject(t, seed, albedo_size=512)
    _, cam = view_camera("front", seed, size)
    alpha = coverage(subject.mesh, cam)[..., None]  # the ambient emitter is white behind the head
    photo = (alpha * render(subject.mesh, subject.albedo, cam, "ambient", spp=64, seed=seed)).astype(np.float32)
    tex, _ = project_photons(photo, t.mesh, cam, texture_size)
    mask = np.ones(photo.shape[:2], bool)
    before = photo_loss(t.mesh, tex, cam, photo, mask)
    t0 = time.perf_counter()
    res = refine_view(t.mesh, tex, cam, photo, mask, iters, weights)
    wall = time.perf_counter() - t0
    after = photo_loss(res.mesh, tex, cam, photo, mask)
    out = {"size": size, "iters": iters, "seed": seed, "weights": weights.__dict__,
           "L_photo_before": before, "L_photo_after": after, "wall_s": wall,
           "s_per_iter_median": float(np.median(res.history["seconds"][1:] or res.history["seconds"])),
           "history": res.history}
    try:
        for name, m in (("template", t.mesh), ("refined", res.mesh)):
            g = evaluate_geometry(m, subject.mesh)
            out[f"scan_to_mesh_{name}"] = {k: g[k] for k in ("median_mm", "mean_mm", "p95_mm")}
        out["max_vertex_move_mm"] = float(1e3 * np.linalg.norm(res.mesh.vertices - t.mesh.vertices, axis=1).max())
    except Exception as e:  # report, never hide
        out["evaluate_error"] = repr(e)
    return out


if __name__ == "__main__":
    size = int(sys.argv[1]) if len(sys.argv) > 1 else 128
    iters = int(sys.argv[2]) if len(sys.argv) > 2 else 20
    r = run(size, iters)
    print(json.dumps({k: v for k, v in r.items() if k != "history"}, indent=1))
    print("L_photo per iter", np.round(r["history"]["L_photo"], 5).tolist())
    Path("benchmarks/results/refine_view_smoke.json").write_text(json.dumps(r, indent=1))
