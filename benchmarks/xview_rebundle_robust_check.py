"""Check: does the robust re-gauge change the second outer iteration's bundle of runs made before it?

    .venv/bin/python benchmarks/xview_rebundle_robust_check.py \\
        runs/bench/refine/s13_fresh57_61_hires/full/seed00{57,58,59,60,61} \\
        --out benchmarks/results/xview_rebundle_robust_check.json

For each finished refinement run (made with ``xview_regauge = "similarity"``) the bundle of outer
iteration 1 (:func:`mitsuface.refine_run.rebundle_cameras`: the refine_0 mesh, the prepare_0
cameras, the run's photos and alignment) is solved again with ``scenes/refine_xview.toml`` (now
``"robust"``); reports each view's leave-one-out turn, whether a view was left out, and the
largest rotation (deg) between the new cameras and the run's stored prepare_1 cameras. Captures
at ``runs/bench/refine_captures/seed{S}_1024``. Reads no truth.
"""
import argparse
import json
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def main():
    from mitsuface.align_rigid import rotation_angle_deg
    from mitsuface.camera import Camera
    from mitsuface.refine_run import _load_photos, load_config, rebundle_cameras
    from mitsuface.template import load_template
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("runs", nargs="+")
    ap.add_argument("--config", default="scenes/refine_xview.toml")
    ap.add_argument("--capture", default="runs/bench/refine_captures/seed{seed}_1024/capture")
    ap.add_argument("--out", required=True)
    a = ap.parse_args()
    cfg = load_config(REPO / a.config)
    t = load_template("makehuman")
    views = list(cfg.views)
    rows = {}
    for run in map(Path, a.runs):
        seed = run.name[4:]
        photos = _load_photos(run / "align", REPO / a.capture.format(seed=seed), views)
        mesh = t.mesh.with_vertices(np.load(run / "refine_0" / "vertices.npy"))
        cams = {v: Camera.from_json((run / "prepare_0" / f"{v}_camera.json").read_text()) for v in views}
        new, info = rebundle_cameras(mesh, views, cams, photos, cfg, False, 1)
        old = {v: Camera.from_json((run / "prepare_1" / f"{v}_camera.json").read_text()) for v in views}
        rg = info["regauge"] or {}
        rows[seed] = {"run": str(run), "robust_shift_deg": rg.get("robust_shift_deg"),
                      "robust_dropped": rg.get("robust_dropped"),
                      "max_rotation_vs_stored_deg": float(max(rotation_angle_deg(new[v].R, old[v].R)
                                                              for v in views))}
        print(seed, rows[seed], flush=True)
        Path(a.out).write_text(json.dumps({"note": __doc__.split("\n\n")[1].replace("\n", " "),
                                           "config": a.config, "xview_regauge": cfg.xview_regauge,
                                           "runs": rows}, indent=1))


if __name__ == "__main__":
    main()
