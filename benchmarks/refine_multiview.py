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
  ls_*         Large Steps (refine_geometry.SEM_LARGESTEPS: L_sem only, λ 100, uniform Adam lr 3e-3,
               300 iterations per outer), flows and L_sem masks recomputed on the refined mesh;
               _band/_band2 = samples within 4/2 px of a segmentation boundary, _noears = none on
               the ears, _oN = N outer iterations with all views, _ff = front view first,
               ls_front_* = front view only. Best: ls_sem_band2_o3_noears.
  e.g. ``python benchmarks/refine_multiview.py 256 30 1,2,3 ls_sem_band2_o3_noears``
  (REFINE_MULTIVIEW_MESHES=DIR keeps the refined vertices as DIR/<variant>_seed<N>.npy)
Scan-to-mesh error: ``evaluate_cli`` of the written PLY against the truth folder.

``python benchmarks/refine_multiview.py [size] [iters] [seeds,...] [variants,...]``
→ benchmarks/results/refine_multiview.json (rewritten after every run, so partial results survive).
"""
import json
import os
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
from mitsuface.refine_geometry import SEM_LARGESTEPS, RefineView, Weights, refine_views
from mitsuface.refine_geometry import sem_mask as make_sem_mask
from mitsuface.segment_face import truth_to_seg
from mitsuface.synth import DEFAULT_VIEWS, synthesize, write_mesh_files
from mitsuface.template import load_template
from mitsuface.warp_flow import compute_flow, warp_image

OUT = Path(os.environ.get("REFINE_MULTIVIEW_OUT", "benchmarks/results/refine_multiview.json"))
TEX = 512
REG = Weights(edge=10.0, laplace=100.0, lr=1e-4)
#: Large Steps (λ 100, uniform Adam, lr 3e-3) with L_sem only (refine_geometry.SEM_LARGESTEPS).
LS = SEM_LARGESTEPS
LS30 = replace(LS, largesteps=30.0, lr=1e-2)
LS_PHOTO = replace(LS, photo=1.0)
A5 = DEFAULT_VIEWS
# name: views, warp, sem, outer, weights, iters (None = --iters), band (L_sem boundary band px,
# 0 = all covered pixels), front_first (outer iteration 0 with the front view only, §4.4)
VARIANTS = {
    "front": dict(views=("front",), warp=False, sem=False, outer=1, weights=Weights()),
    "all5": dict(views=A5, warp=False, sem=False, outer=1, weights=Weights()),
    "all5_warp": dict(views=A5, warp=True, sem=False, outer=1, weights=Weights()),
    "all5_warp_sem": dict(views=A5, warp=True, sem=True, outer=1, weights=Weights()),
    "all5_warp_sem_o2": dict(views=A5, warp=True, sem=True, outer=2, weights=Weights()),
    "all5_reg": dict(views=A5, warp=False, sem=False, outer=1, weights=REG),
    "all5_warp_sem_reg": dict(views=A5, warp=True, sem=True, outer=1, weights=REG),
    "front_reg": dict(views=("front",), warp=False, sem=False, outer=1, weights=REG),
    # Large Steps variants (iterations fixed: L_sem-only iterations cost ~0.1 s, not ~4 s)
    "ls_sem": dict(views=A5, warp=False, sem=True, outer=1, weights=LS, iters=300, band=0),
    "ls_sem_band": dict(views=A5, warp=False, sem=True, outer=1, weights=LS, iters=300, band=4),
    "ls_sem_band_o2": dict(views=A5, warp=False, sem=True, outer=2, weights=LS, iters=300, band=4),
    "ls_sem_band_o3": dict(views=A5, warp=False, sem=True, outer=3, weights=LS, iters=300, band=4),
    "ls_sem_band2_o3": dict(views=A5, warp=False, sem=True, outer=3, weights=LS, iters=300, band=2),
    "ls_sem_band_o3_cos": dict(views=A5, warp=False, sem=True, outer=3,
                               weights=replace(LS, sem_min_cos=0.3), iters=300, band=4),
    "ls_sem_band_o3_edge10": dict(views=A5, warp=False, sem=True, outer=3,
                                  weights=replace(LS, edge=10.0), iters=300, band=4),
    "ls_sem_band_o3_noears": dict(views=A5, warp=False, sem=True, outer=3, weights=LS, iters=300,
                                  band=4, exclude=("ears",)),
    "ls_sem_band2_o3_noears": dict(views=A5, warp=False, sem=True, outer=3, weights=LS, iters=300,
                                   band=2, exclude=("ears",)),
    "ls_front_sem_band": dict(views=("front",), warp=False, sem=True, outer=1, weights=LS, iters=300,
                              band=4),
    "ls30_sem_band_o2": dict(views=A5, warp=False, sem=True, outer=2, weights=LS30, iters=300,
                             band=4),
    "ls_sem_o2": dict(views=A5, warp=False, sem=True, outer=2, weights=LS, iters=300, band=0),
    "ls_sem_band_o2_ff": dict(views=A5, warp=False, sem=True, outer=2, weights=LS, iters=300, band=4,
                              front_first=True),
    "ls_sem_band_o2_photo": dict(views=A5, warp=True, sem=True, outer=2, weights=[LS, LS_PHOTO],
                                 iters=[300, 20], band=4),
    "ls_photo_warp": dict(views=A5, warp=True, sem=False, outer=1, weights=LS_PHOTO, iters=30),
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


def make_view(t, mesh, d, warp: bool, sem: bool, prev, band: float = 0.0, texture: bool = True,
              exclude=()):
    cam, photo = d["camera"], d["photo"]
    info = {}
    f = None
    seg_render = None
    if warp or sem:
        seg_render = render_segmentation(t, mesh, cam)
        t0 = time.perf_counter()
        f = compute_flow(d["seg_photo"], seg_render)
        info["flow_s"] = round(time.perf_counter() - t0, 2)
        info["max_flow_px"] = round(float(np.linalg.norm(f, axis=2).max()), 2)
    if texture:
        img = warp_image(photo, f) if warp else photo
        t0 = time.perf_counter()
        tex, _ = project_photons(img, mesh, cam, TEX, prev)
        info["projection_s"] = round(time.perf_counter() - t0, 2)
    else:  # weights.photo == 0: no render, the texture is never looked at
        tex = np.zeros((8, 8, 3), np.float32)
    sem_mask = None
    if sem:
        sem_mask = make_sem_mask(t, mesh, cam, seg_render, band, tuple(exclude))
    rv = RefineView(tex, cam, photo, np.ones(photo.shape[:2], bool),
                    flow=f if sem else None, sem_mask=sem_mask)
    return rv, info


def _per_outer(x, outer):
    return list(x) if isinstance(x, (list, tuple)) else [x] * outer


def run_variant(t, vdata, truth_dir, name, iters, seed):
    cfg = VARIANTS[name]
    outer, warp, sem, band = cfg["outer"], cfg["warp"], cfg["sem"], cfg.get("band", 0)
    ws = _per_outer(cfg["weights"], outer)
    its = _per_outer(cfg.get("iters") or iters, outer)
    prev = cv2.resize(t.albedo.astype(np.float32), (TEX, TEX), interpolation=cv2.INTER_AREA)
    mesh = t.mesh
    rec = {"variant": name, "seed": seed, "views": list(cfg["views"]), "warp": warp, "sem": sem,
           "outer": outer, "iters": its, "band_px": band,
           "front_first": cfg.get("front_first", False),
           "weights": [w.__dict__ for w in ws], "outer_runs": []}
    t_all = time.perf_counter()
    for k in range(outer):
        names = ("front",) if (k == 0 and cfg.get("front_first")) else cfg["views"]
        infos, rvs = {}, []
        for v in names:
            rv, info = make_view(t, mesh, vdata[v], warp, sem, prev, band, ws[k].photo != 0,
                                 cfg.get("exclude", ()))
            rvs.append(rv)
            infos[v] = info
        t0 = time.perf_counter()
        res = refine_views(mesh, rvs, its[k], ws[k], spp=8, seed=seed * 7 + 100000 * k)
        wall = time.perf_counter() - t0
        h = res.history
        mesh = res.mesh
        rec["outer_runs"].append({
            "views": list(names), "prep": infos, "refine_s": round(wall, 1),
            "s_per_iter_median": round(float(np.median(h["seconds"][1:] or h["seconds"])), 3),
            "L_photo_first_last": [round(h["L_photo"][0], 6), round(h["L_photo"][-1], 6)],
            "L_sem_first_last": [round(h["L_sem"][0], 4), round(h["L_sem"][-1], 4)],
            "E_first_last": [round(h["E"][0], 6), round(h["E"][-1], 6)],
            "geometry": geometry(mesh, truth_dir)})
    rec["total_s"] = round(time.perf_counter() - t_all, 1)
    rec["max_vertex_move_mm"] = round(float(1e3 * np.linalg.norm(mesh.vertices - t.mesh.vertices,
                                                                  axis=1).max()), 3)
    rec["flipped_faces"] = flipped_faces(t.mesh, mesh)
    if os.environ.get("REFINE_MULTIVIEW_MESHES"):  # keep the refined vertices for later checks
        keep = Path(os.environ["REFINE_MULTIVIEW_MESHES"])
        keep.mkdir(parents=True, exist_ok=True)
        np.save(keep / f"{name}_seed{seed}.npy", mesh.vertices)
    rec["after"] = rec["outer_runs"][-1]["geometry"]
    return rec


def flipped_faces(before, after) -> int:
    """Faces whose normal turned by more than 90° from ``before`` to ``after`` (same topology)."""
    def normals(m):
        v = m.vertices.astype(np.float64)
        f = m.faces
        return np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    return int(((normals(before) * normals(after)).sum(1) <= 0).sum())


def main():
    import argparse
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("size", nargs="?", type=int, default=256, help="image size, px (default 256)")
    ap.add_argument("iters", nargs="?", type=int, default=30,
                    help="Adam iterations of variants without their own (default 30)")
    ap.add_argument("seeds", nargs="?", default="1,2", help="comma-separated seeds (default 1,2)")
    ap.add_argument("variants", nargs="?", default=",".join(VARIANTS),
                    help="comma-separated variants: " + ", ".join(VARIANTS))
    a = ap.parse_args()
    size, iters = a.size, a.iters
    seeds = [int(s) for s in a.seeds.split(",")]
    variants = a.variants.split(",")
    bad = [v for v in variants if v not in VARIANTS]
    if bad:
        ap.error(f"unknown variant(s) {bad}")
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
            rec["loadavg"] = [round(x, 2) for x in os.getloadavg()]
            result["runs"] = [r for r in result["runs"]
                              if not (r["seed"] == seed and r["variant"] == name
                                      and r["iters"] in (iters, rec["iters"]))]
            result["runs"].append(rec)
            OUT.write_text(json.dumps(result, indent=1))
            print(f"seed {seed} {name}: median {rec['before']['median_mm']} -> {rec['after']['median_mm']} mm "
                  f"({rec['total_s']} s, {rec['outer_runs'][-1]['s_per_iter_median']} s/iter)", flush=True)


if __name__ == "__main__":
    main()
