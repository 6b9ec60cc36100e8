"""Diagnosis: alignment runs with every pose replaced by the truth camera in the fitted head's frame.

    .venv/bin/python benchmarks/truth_cameras.py --seeds 21-25 \\
        --align 'runs/bench/metric_scale/seeds21-25/seed{seed:04d}' \\
        --truth 'runs/bench/refine_captures/seed{seed:04d}_512/truth' \\
        --out runs/bench/truthcam/seeds21-25

Each run is copied to ``--out/seedNNNN`` and its ``poses/<view>.json`` replaced by the truth
camera moved into the frame of the run's fitted head: with X_truth ≈ R X_fit + t
(:func:`mitsuface.evaluate.head_gauge`), x = R_c X_truth + t_c gives R' = R_c R, t' = R_c t + t_c,
so `evaluate --run` reports 0 errors relative to the fitted head. Then e.g. ``benchmarks/refine.py
--align-pattern '<out>/seed{seed:04d}'`` measures what the refinement does with exact cameras
(``benchmarks/results/refine_truthcam_dev.json``). For diagnosis only: nothing in the pipeline
reads truth.
"""
import argparse
import json
import shutil
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", default="21-25")
    ap.add_argument("--align", required=True, help="alignment run pattern, {seed}")
    ap.add_argument("--truth", required=True, help="truth folder pattern, {seed}")
    ap.add_argument("--out", required=True, help="folder for the copies (replaced)")
    a = ap.parse_args()
    from mitsuface.camera import Camera
    from mitsuface.cli import _parse_seeds
    from mitsuface.evaluate import head_gauge
    for seed in _parse_seeds(a.seeds):
        src, truth = Path(a.align.format(seed=seed)), Path(a.truth.format(seed=seed))
        dst = Path(a.out) / f"seed{seed:04d}"
        if dst.exists():
            shutil.rmtree(dst)
        shutil.copytree(src, dst)
        g = head_gauge(src, truth)
        if g is None:
            raise SystemExit(f"{src}: no head gauge (identity.json or truth mesh missing)")
        R, t = np.asarray(g["R"]), np.asarray(g["t"])
        views = json.loads((truth / "views.json").read_text())
        for pf in sorted((dst / "poses").glob("*.json")):
            if pf.stem.endswith(".info") or pf.stem not in views:
                continue
            tc = Camera.from_json(views[pf.stem]["camera"])
            pf.write_text(Camera(tc.K, tc.width, tc.height, tc.R @ R, tc.R @ t + tc.t).to_json())
        print(f"seed {seed}: head gauge {g['translation_mm']} mm, {g['rotation_deg']} deg -> {dst}")


if __name__ == "__main__":
    main()
