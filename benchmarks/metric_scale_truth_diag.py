"""Diagnosis: is the dual-camera metric scale right, and how much does size matter to the metric?

    .venv/bin/python benchmarks/metric_scale_truth_diag.py --seeds 49 --refine-tag s11_fresh47_51 \\
        --out benchmarks/results/metric_scale_truth_diag.json

Per subject (1024-px capture ``runs/bench/refine_captures/seed{S}_1024``, alignment
``runs/bench/align1024/seed{S}``): the stereo scale search of :mod:`mitsuface.metric_scale`
(:func:`estimate_stereo_scale` over front, left45, right45, the alignment's photo segmentations) on
(a) the truth mesh with the truth cameras (≈ 1 when the search is unbiased), (b) the alignment's
metric head with its cameras (1 by construction), (c) the refined mesh of a preset run
(``runs/bench/refine/<tag>/full/seed{S}/refine_1``) with the cameras it ended with; and the
face-crop median (``evaluate.geometry_errors``) of the landmark-fitted head scaled by 0.97–1.02
and by the metric scale. Reads truth for the comparison only.
"""
import argparse
import json
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
VIEWS = ("front", "left45", "right45")
SIZES = (0.97, 0.98, 0.99, 1.0, 1.01, 1.02)


def main():
    import cv2
    from mitsuface.camera import Camera
    from mitsuface.cli import _parse_seeds
    from mitsuface.detect_landmarks import load_rgb8
    from mitsuface.evaluate import geometry_errors, load_mesh_file
    from mitsuface.metric_scale import estimate_stereo_scale, stereo_view
    from mitsuface.project_photons import fitted_head
    from mitsuface.template import load_template
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", default="49")
    ap.add_argument("--refine-tag", default="s11_fresh47_51")
    ap.add_argument("--out", required=True)
    a = ap.parse_args()
    t = load_template("makehuman")
    per = {}
    for s in _parse_seeds(a.seeds):
        cap, al = REPO / f"runs/bench/refine_captures/seed{s:04d}_1024", REPO / f"runs/bench/align1024/seed{s:04d}"
        run = REPO / f"runs/bench/refine/{a.refine_tag}/full/seed{s:04d}"
        tv = json.loads((cap / "truth" / "views.json").read_text())
        B = json.loads((cap / "capture" / "cameras.json").read_text())["stereo"]["baseline_m"]
        truth = load_mesh_file(cap / "truth" / "mesh.ply")
        sets = {"truth": (truth, lambda v: Camera.from_json(tv[v]["camera"])),
                "aligned": (fitted_head(al, t), lambda v: Camera.from_json((al / "poses" / f"{v}.json").read_text()))}
        if (run / "refine_1" / "vertices.npy").is_file():
            sets["refined"] = (t.mesh.with_vertices(np.load(run / "refine_1" / "vertices.npy").astype(np.float32)),
                               lambda v: Camera.from_json((run / "refine_1" / "cameras" / f"{v}.json").read_text()))
        row = {"stereo_scale": {}}
        for name, (mesh, camf) in sets.items():
            sv = []
            for v in VIEWS:
                face = cv2.imread(str(al / "segmentation" / f"{v}_photo.png"), cv2.IMREAD_UNCHANGED) > 0
                sv.append(stereo_view(load_rgb8(cap / "capture" / f"{v}.jpg"),
                                      load_rgb8(cap / "capture" / f"{v}_stereo.jpg"), mesh, camf(v), face, B))
            row["stereo_scale"][name] = round(float(estimate_stereo_scale(sv)[0]), 4)
        lf = fitted_head(al, t, metric=False)
        ms = float(json.loads((al / "identity.json").read_text())["scale"])

        def crop_median(k):
            ge = geometry_errors(lf.with_vertices((lf.vertices * k).astype(np.float32)), truth)
            return round(float(1e3 * np.nanmedian(ge.errors_m[ge.crop])), 4)
        row["metric_scale"] = ms
        row["face_crop_median_mm_by_size"] = {f"{k:g}": crop_median(k) for k in SIZES}
        row["face_crop_median_mm_metric"] = crop_median(ms)
        per[str(s)] = row
        print(s, json.dumps(row), flush=True)
    Path(a.out).write_text(json.dumps({"note": __doc__.split("\n\n")[2].replace("\n", " "),
                                       "refine_tag": a.refine_tag, "per_seed": per}, indent=1))


if __name__ == "__main__":
    main()
