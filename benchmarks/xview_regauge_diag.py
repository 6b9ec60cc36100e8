"""Diagnosis: how the bundle's cameras are put back onto the aligned ones ([run] xview_regauge).

    .venv/bin/python benchmarks/xview_regauge_diag.py --seeds 42-51 \\
        --out benchmarks/results/xview_regauge_diag.json

For each subject (1024-px capture and alignment: ``runs/bench/refine_captures/seed{S}_1024``,
``runs/bench/align1024/seed{S}``) the ``bundle`` stage of ``mitsuface refine`` with
``scenes/refine_xview.toml`` is run twice into a temporary folder (``stop_after="bundle"``): with
``xview_regauge = "similarity"`` (the preset: rotation, translation and scale onto the aligned
cameras) and ``"translation"`` (translation and scale only: the bundle's own orientation of the
cameras against the start mesh is kept). Every camera set is compared with the truth in the
fitted head's frame (benchmarks/refine.py ``camera_pose_errors``: rotation deg, translation and
camera-centre mm). Reads truth for the comparison only; no refinement runs.
"""
import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "benchmarks"))

VIEWS = ("front", "left45", "right45")
MODES = ("similarity", "translation")


def main():
    from mitsuface.cli import _parse_seeds
    from mitsuface.refine_run import load_config, refine_capture
    from refine import _code_state, camera_pose_errors
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", default="42-51")
    ap.add_argument("--capture", default="runs/bench/refine_captures/seed{seed:04d}_1024")
    ap.add_argument("--align", default="runs/bench/align1024/seed{seed:04d}")
    ap.add_argument("--config", default="scenes/refine_xview.toml")
    ap.add_argument("--out", required=True)
    ap.add_argument("--keep", default=None,
                    help="keep each bundle stage's cameras under KEEP/seed{S}/{mode}/ (poses/*.json, bundle.json)")
    a = ap.parse_args()
    per = {}
    for seed in _parse_seeds(a.seeds):
        cap, al = REPO / a.capture.format(seed=seed), REPO / a.align.format(seed=seed)
        row = {}
        for mode in MODES:
            cfg = load_config(REPO / a.config, xview_regauge=mode)
            with tempfile.TemporaryDirectory() as td:
                run = Path(td) / "run"
                refine_capture(cap / "capture", run, cfg, progress=False, align_run=al,
                               stop_after="bundle")
                e = camera_pose_errors(run, al, cap / "truth")
                if a.keep:
                    import shutil
                    dst = Path(a.keep) / f"seed{seed:04d}" / mode
                    shutil.rmtree(dst, ignore_errors=True)
                    shutil.copytree(run / "bundle", dst)
            row.setdefault("aligned", e["aligned"])
            row[mode] = e["bundle"]
        per[str(seed)] = row
        print(seed, {k: [row[k][v]["rotation_deg"] for v in VIEWS] for k in row}, flush=True)
    sets = ("aligned",) + MODES
    med = {k: {q: {v: round(float(np.median([per[s][k][v][q] for s in per])), 3) for v in VIEWS}
               for q in ("rotation_deg", "translation_mm", "position_mm")} for k in sets}
    worst = {k: {v: round(float(max(per[s][k][v]["rotation_deg"] for s in per)), 3) for v in VIEWS}
             for k in sets}
    out = {"note": __doc__.split("\n\n")[2].replace("\n", " "), "code": _code_state(),
           "config": a.config, "seeds": list(per), "median": med, "rotation_max_deg": worst,
           "per_seed": per}
    Path(a.out).write_text(json.dumps(out, indent=1))
    print(json.dumps(med["aligned"]["rotation_deg"]), json.dumps(med["similarity"]["rotation_deg"]),
          json.dumps(med["translation"]["rotation_deg"]))


if __name__ == "__main__":
    main()
