"""Diagnosis: do the L_xview correspondences fix the cameras better than the alignment did?

    .venv/bin/python benchmarks/xview_bundle_diag.py --seeds 21-25 \\
        --align 'runs/bench/metric_scale/seeds21-25/seed{seed:04d}' \\
        --capture 'runs/bench/refine_captures/seed{seed:04d}_512' \\
        --out benchmarks/results/xview_bundle_diag.json

For each subject: the landmark-fitted start mesh and the aligned cameras at 512 px, the L_xview
pairs among front / left45 / right45 (:func:`mitsuface.cross_view.pair_terms`), then
:func:`mitsuface.xview_bundle.bundle_adjust`. Each camera is compared with the truth camera
moved into the fitted head's frame (:func:`mitsuface.evaluate.head_gauge`, as
benchmarks/truth_cameras.py): rotation (deg) and camera-centre (mm) error, and the gauge-free
relative pose of every ±45° camera to the front one (rotation deg, centre offset mm), before and
after. Reads truth for the comparison only. ``benchmarks/results/xview_bundle_diag.json`` holds
five runs of it (σ_mesh 5 / 50 mm, tracks or not, front fixed), one per key of "settings".
"""
import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

VIEWS = ("front", "left45", "right45")


def _rot_deg(Ra, Rb):
    return float(np.degrees(np.arccos(np.clip((np.trace(Ra @ Rb.T) - 1) / 2, -1, 1))))


def errors(cams, truth, front="front"):
    out = {}
    for v, c in cams.items():
        t = truth[v]
        e = {"rotation_deg": round(_rot_deg(c.R, t.R), 3),
             "centre_mm": round(float(1e3 * np.linalg.norm(c.center - t.center)), 2)}
        if v != front:
            # relative pose camera v w.r.t. the front camera: R_rel = R_v R_fᵀ, centre in front frame
            Rr, Rt = c.R @ cams[front].R.T, t.R @ truth[front].R.T
            cr = cams[front].R @ (c.center - cams[front].center)
            ct = truth[front].R @ (t.center - truth[front].center)
            e["relative_rotation_deg"] = round(_rot_deg(Rr, Rt), 3)
            e["relative_centre_mm"] = round(float(1e3 * np.linalg.norm(cr - ct)), 2)
        out[v] = e
    return out


def structure_error(points, truth_mesh, R, t):
    """Median distance (mm) of triangulated points (fitted-head frame) to the truth surface after a
    rigid point-to-plane ICP started from the head gauge X_truth ≈ R X + t."""
    from mitsuface.evaluate import SurfaceIndex, icp
    Ri, ti = icp(truth_mesh.vertices, truth_mesh.faces, points, R0=R.T, t0=-R.T @ t)
    # points ≈ truth @ Ri.T + ti  →  truth frame: (points − ti) @ Ri
    q = (points - ti) @ Ri
    d = SurfaceIndex(truth_mesh.vertices, truth_mesh.faces).closest(q)[1]
    return round(float(1e3 * np.median(d)), 4)


def triangulated(cams, pairs):
    from mitsuface.cross_view import triangulate
    return np.concatenate([triangulate(cams[p.src], p.target_j, cams[p.dst], p.target_k)[0]
                           for p in pairs])


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", default="21-25")
    ap.add_argument("--align", required=True)
    ap.add_argument("--capture", required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--fixed", default="", help="comma-separated views kept fixed")
    ap.add_argument("--rounds", type=int, default=1, help="pair terms → BA rounds")
    ap.add_argument("--iters", type=int, default=30, help="LM steps per round")
    ap.add_argument("--sigma-mesh", type=float, default=None,
                    help="gauge prior σ (m; default xview_bundle.SIGMA_MESH_M)")
    ap.add_argument("--merge", action="store_true", help="join the pairs into tracks")
    ap.add_argument("--write-align", default=None,
                    help="folder: copy each alignment run there (seedNNNN) with the adjusted poses")
    a = ap.parse_args()
    from mitsuface.camera import Camera
    from mitsuface.cli import _parse_seeds
    from mitsuface.cross_view import PAIRS, pair_terms
    from mitsuface.evaluate import head_gauge
    from mitsuface.project_photons import fitted_head, project_photons
    from mitsuface.refine_run import _load_photos, _small, scale_camera
    from mitsuface.template import load_template
    from mitsuface.xview_bundle import bundle_adjust
    t = load_template("makehuman")
    rows = []
    for seed in _parse_seeds(a.seeds):
        adir, cap = Path(a.align.format(seed=seed)), Path(a.capture.format(seed=seed))
        mesh = fitted_head(adir, t)
        photos = _load_photos(adir, cap, VIEWS)
        g = head_gauge(adir, cap / "truth")
        R, tt = np.asarray(g["R"]), np.asarray(g["t"])
        tv = json.loads((cap / "truth" / "views.json").read_text())
        cams, truth, small = {}, {}, {}
        for v in VIEWS:
            c = scale_camera(Camera.from_json((adir / "poses" / f"{v}.json").read_text()), 512)
            tc = scale_camera(Camera.from_json(tv[v]["camera"]), 512)
            truth[v] = Camera(tc.K, tc.width, tc.height, tc.R @ R, tc.R @ tt + tc.t)
            img, seg = _small(photos[v], c)
            cams[v], small[v] = c, (img, seg > 0)
        before = errors(cams, truth)
        from mitsuface.evaluate import load_mesh_file
        from mitsuface.project_photons import _interp
        tmesh = load_mesh_file(cap / "truth" / "mesh.ply")
        cams_start = dict(cams)
        t0 = time.perf_counter()
        infos = []
        for _ in range(a.rounds):
            tex = {v: project_photons(small[v][0], mesh, cams[v], 1024)[0] for v in VIEWS}
            pairs = [pair_terms(mesh, small[j][0], cams[j], small[d][0], cams[d], small[d][1], 1024,
                                texture_j=tex[j], src=j, dst=d)
                     for j in VIEWS for d in PAIRS[j] if d in VIEWS]
            if not infos:
                first_pairs = pairs
            kw = {} if a.sigma_mesh is None else {"sigma_mesh_m": a.sigma_mesh}
            cams, info = bundle_adjust(cams, pairs, mesh, fixed=[v for v in a.fixed.split(",") if v],
                                       iters=a.iters, merge=a.merge, **kw)
            infos.append(info)
        after = errors(cams, truth)
        # structure quality on the first round's correspondences: triangulated with the aligned,
        # the adjusted and the truth cameras, and the start surface points themselves
        pairs0 = first_pairs
        xs = np.concatenate([_interp(mesh.vertices.astype(np.float64), mesh, p.samples.face,
                                     p.samples.bary) for p in pairs0])
        struct = {"start_surface": structure_error(xs, tmesh, R, tt),
                  "aligned": structure_error(triangulated(cams_start, pairs0), tmesh, R, tt),
                  "adjusted": structure_error(triangulated(cams, pairs0), tmesh, R, tt),
                  "truth": structure_error(triangulated(truth, pairs0), tmesh, R, tt)}
        if a.write_align:
            import shutil
            dst = Path(a.write_align) / f"seed{seed:04d}"
            if dst.exists():
                shutil.rmtree(dst)
            shutil.copytree(adir, dst)
            for v in VIEWS:
                full = Camera.from_json((adir / "poses" / f"{v}.json").read_text())
                (dst / "poses" / f"{v}.json").write_text(
                    Camera(full.K, full.width, full.height, cams[v].R, cams[v].t).to_json())
        row = {"seed": seed, "seconds": round(time.perf_counter() - t0, 1), "before": before,
               "after": after, "bundle": infos,
               "structure_median_mm": struct}
        print(json.dumps({"seed": seed, "before": before, "after": after,
                          "reproj": [i["reprojection_median_px"] for i in infos],
                          "steps": [i["steps"] for i in infos], "structure": struct}))
        rows.append(row)
    summary = {}
    for key in ("before", "after"):
        for v in VIEWS:
            for m in ("rotation_deg", "centre_mm", "relative_rotation_deg", "relative_centre_mm"):
                vals = [r[key][v][m] for r in rows if m in r[key][v]]
                if vals:
                    summary[f"{key}.{v}.{m}"] = round(float(np.median(vals)), 3)
    for k in ("start_surface", "aligned", "adjusted", "truth"):
        summary[f"structure.{k}"] = round(float(np.median([r["structure_median_mm"][k]
                                                            for r in rows])), 4)
    Path(a.out).write_text(json.dumps({"seeds": a.seeds, "fixed": a.fixed, "rounds": a.rounds,
                                       "iters": a.iters, "sigma_mesh_m": a.sigma_mesh,
                                       "merge": a.merge, "median_over_seeds": summary,
                                       "rows": rows}, indent=1))
    print(json.dumps(summary, indent=1))


if __name__ == "__main__":
    main()
