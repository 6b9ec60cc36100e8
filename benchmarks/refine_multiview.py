"""Oracle-pose multi-view refinement study (§4.3–4.4) on synthetic subjects.

For each seed: synthesize (``size`` px, spp 8, views front/left45/right45/left90/right90), take the
TRUTH cameras (truth/views.json, so alignment error is excluded) and start from the neutral
template mesh. Per view: photo I^R = capture JPEG (linear, ``imageio.load_image``), blacked out
outside the truth silhouette (truth/labels_<view>.png != 255) with L_photo over *all* pixels (as in
refine_view_smoke: the refine render's empty background is black, so silhouette mismatches count
both ways); surrogate texture = ``project_photons`` of I^R (or of the warped I^W) onto the current
mesh from that view, previous texture = template albedo (as ``surrogate_view``); flow f =
``compute_flow(truth_to_seg(labels), render_segmentation(template, mesh, cam))`` (truth labels
stand in for a perfect photo segmentation).

Variants (``refine_views``; outer iterations re-project textures / re-flow on the refined mesh):
  front        front view only, no warp
  all5         five views, no warp
  all5_warp    five views, textures from the warped photos
  all5_warp_sem  five views, warped textures + L_sem with the flow targets
  *_o2         a second outer iteration (textures and flows recomputed on the refined mesh)
  *_reg        stronger regularizers / smaller lr
Scan-to-mesh error: ``evaluate_cli`` of the written PLY against the truth folder.

``python benchmarks/refine_multiview.py [size] [iters] [seeds,...] [variants,...]``
→ benchmarks/results/refine_multiview.json (rewritten after every run, so partial results survive).
"""
import json
import os
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np

from mitsuface.camera import Camera
from mitsuface.evaluate import evaluate_cli
from mitsuface.imageio import load_image
from mitsuface.project_photons import project_photons, render_segmentation
from mitsuface.refine_geometry import RefineView, Weights, refine_views
from mitsuface.segment_face import truth_to_seg
from mitsuface.synth import DEFAULT_VIEWS, synthesize, write_mesh_files
from mitsuface.template import load_template
from mitsuface.warp_flow import compute_flow, warp_image

OUT = Path(os.environ.get("REFINE_MULTIVIEW_OUT", "benchmarks/results/refine_multiview.json"))
TEX = 512
REG = Weights(edge=10.0, laplace=100.0, lr=1e-4)
VARIANTS = {  # name: (views, warp, sem, outer, weights)
    "front": (("front",), False, False, 1, Weights()),
    "all5": (DEFAULT_VIEWS, False, False, 1, Weights()),
    "all5_warp": (DEFAULT_VIEWS, True, False, 1, Weights()),
    "all5_warp_sem": (DEFAULT_VIEWS, True, True, 1, Weights()),
    "all5_warp_sem_o2": (DEFAULT_VIEWS, True, True, 2, Weights()),
    "all5_reg": (DEFAULT_VIEWS, False, False, 1, REG),
    "all5_warp_sem_reg": (DEFAULT_VIEWS, True, True, 1, REG),
    "front_reg": (("front",), False, False, 1, REG),
}


def geometry(mesh, truth_dir):
    with tempfile.TemporaryDirectory() as d:
        write_mesh_files(mesh, Path(d), "pred")
        g = evaluate_cli(Path(d) / "pred.ply", truth_dir)["geometry"]
    return {"median_mm": round(g["median_mm"], 4), "mean_mm": round(g["mean_mm"], 4),
            "p95_mm": round(g["p95_mm"], 4),
            "regions_median_mm": {k: round(v["median_mm"], 4) for k, v in g["regions"].items()}}


def load_views(folder: Path, t):
    views = json.loads((folder / "truth/views.json").read_text())
    out = {}
    for v in DEFAULT_VIEWS:
        cam = Camera.from_json(views[v]["camera"])
        labels = cv2.imread(str(folder / f"truth/labels_{v}.png"), cv2.IMREAD_UNCHANGED)
        sil = labels != 255
        photo = (load_image(folder / f"capture/{v}.jpg") * sil[..., None]).astype(np.float32)
        out[v] = {"camera": cam, "photo": photo, "seg_photo": truth_to_seg(labels, t.region_names)}
    return out


def make_view(t, mesh, d, warp: bool, sem: bool, prev):
    cam, photo = d["camera"], d["photo"]
    info = {}
    f = None
    if warp or sem:
        seg_render = render_segmentation(t, mesh, cam)
        t0 = time.perf_counter()
        f = compute_flow(d["seg_photo"], seg_render)
        info["flow_s"] = round(time.perf_counter() - t0, 2)
        info["max_flow_px"] = round(float(np.linalg.norm(f, axis=2).max()), 2)
    img = warp_image(photo, f) if warp else photo
    t0 = time.perf_counter()
    tex, _ = project_photons(img, mesh, cam, TEX, prev)
    info["projection_s"] = round(time.perf_counter() - t0, 2)
    rv = RefineView(tex, cam, photo, np.ones(photo.shape[:2], bool),
                    flow=f if sem else None,
                    sem_mask=(seg_render > 0) if sem else None)
    return rv, info


def run_variant(t, vdata, truth_dir, name, iters, seed):
    names, warp, sem, outer, w = VARIANTS[name]
    prev = cv2.resize(t.albedo.astype(np.float32), (TEX, TEX), interpolation=cv2.INTER_AREA)
    mesh = t.mesh
    rec = {"variant": name, "seed": seed, "views": list(names), "warp": warp, "sem": sem,
           "outer": outer, "iters": iters, "weights": w.__dict__, "outer_runs": []}
    t_all = time.perf_counter()
    for k in range(outer):
        infos, rvs = {}, []
        for v in names:
            rv, info = make_view(t, mesh, vdata[v], warp, sem, prev)
            rvs.append(rv)
            infos[v] = info
        t0 = time.perf_counter()
        res = refine_views(mesh, rvs, iters, w, spp=8, seed=seed * 7 + 100000 * k)
        wall = time.perf_counter() - t0
        h = res.history
        mesh = res.mesh
        rec["outer_runs"].append({
            "prep": infos, "refine_s": round(wall, 1),
            "s_per_iter_median": round(float(np.median(h["seconds"][1:] or h["seconds"])), 3),
            "L_photo_first_last": [round(h["L_photo"][0], 6), round(h["L_photo"][-1], 6)],
            "L_sem_first_last": [round(h["L_sem"][0], 4), round(h["L_sem"][-1], 4)],
            "E_first_last": [round(h["E"][0], 6), round(h["E"][-1], 6)],
            "geometry": geometry(mesh, truth_dir)})
    rec["total_s"] = round(time.perf_counter() - t_all, 1)
    rec["max_vertex_move_mm"] = round(float(1e3 * np.linalg.norm(mesh.vertices - t.mesh.vertices,
                                                                  axis=1).max()), 3)
    rec["after"] = rec["outer_runs"][-1]["geometry"]
    return rec


def main():
    size = int(sys.argv[1]) if len(sys.argv) > 1 else 256
    iters = int(sys.argv[2]) if len(sys.argv) > 2 else 30
    seeds = [int(s) for s in sys.argv[3].split(",")] if len(sys.argv) > 3 else [1, 2]
    variants = sys.argv[4].split(",") if len(sys.argv) > 4 else list(VARIANTS)
    root = Path(tempfile.gettempdir()) / "mitsuface_refine_multiview"
    t = load_template("makehuman")
    result = json.loads(OUT.read_text()) if OUT.is_file() else {"runs": [], "template": {}}
    result.update({"size": size, "spp_synth": 8, "texture_size": TEX, "cameras": "truth",
                   "mask": "photo blacked out outside truth silhouette; L_photo over all pixels",
                   "seg_photo": "truth labels (truth_to_seg)"})
    for seed in seeds:
        folder = root / f"seed{seed}_{size}"
        if not (folder / "truth/subject.json").is_file():
            synthesize(seed, folder, size=size, spp=8, albedo_size=512, progress=False)
        truth_dir = folder / "truth"
        result["template"][str(seed)] = geometry(t.mesh, truth_dir)
        vdata = load_views(folder, t)
        for name in variants:
            rec = run_variant(t, vdata, truth_dir, name, iters, seed)
            rec["before"] = result["template"][str(seed)]
            result["runs"] = [r for r in result["runs"]
                              if not (r["seed"] == seed and r["variant"] == name and r["iters"] == iters)]
            result["runs"].append(rec)
            OUT.write_text(json.dumps(result, indent=1))
            print(f"seed {seed} {name}: median {rec['before']['median_mm']} -> {rec['after']['median_mm']} mm "
                  f"({rec['total_s']} s, {rec['outer_runs'][-1]['s_per_iter_median']} s/iter)", flush=True)


if __name__ == "__main__":
    main()
