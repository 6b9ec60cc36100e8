"""Diagnosis: a re-gauge that one badly aligned camera cannot drag ([run] xview_regauge).

    .venv/bin/python benchmarks/xview_regauge_robust_diag.py --seeds 21-23,52-54,57-61 \\
        --out benchmarks/results/xview_regauge_robust_diag.json

The bundle stage of ``mitsuface refine`` (``scenes/refine_xview.toml``, ``stop_after="bundle"``)
runs once per subject (1024-px capture ``runs/bench/refine_captures/seed{S}_1024`` and alignment
``runs/bench/align1024/seed{S}``); the bundle's cameras before the re-gauge, the aligned cameras
and the start-surface points it re-gauges over are caught (:func:`mitsuface.xview_bundle.regauge`
is wrapped) and every rule of :data:`mitsuface.xview_bundle.REGAUGE_MODES` is applied to the same
bundle ("robust": :func:`mitsuface.xview_bundle.regauge` with ``robust=True``, the
leave-one-view-out test; "worst_left_out": the view that turns it most always left out, the
counterfactual of a zero threshold). Rotation error (deg, geodesic) and camera-centre error (mm) per view
against the truth cameras in the truth head frame (``evaluate.head_gauge``), front / left45 /
right45. The caught inputs are kept (``--keep``), so a rule can be re-scored without the bundle.
Reads truth for the comparison only; no refinement runs.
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


def _errors(cams: dict, g: dict, truth_views: dict) -> dict:
    from mitsuface.camera import Camera
    from mitsuface.evaluate import gauge_camera, pose_errors
    out = {}
    for v in VIEWS:
        c = gauge_camera(cams[v], g["R"], g["t"])
        deg, mm, _ = pose_errors(c, Camera.from_json(truth_views[v]["camera"]))
        out[v] = [round(float(deg), 3), round(float(mm), 2)]
    return out


def main():
    import mitsuface.xview_bundle as xb
    from mitsuface.camera import Camera
    from mitsuface.cli import _parse_seeds
    from mitsuface.evaluate import head_gauge
    from mitsuface.refine_run import load_config, refine_capture
    from refine import _code_state
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", default="21-23,52-54,57-61")
    ap.add_argument("--capture", default="runs/bench/refine_captures/seed{seed:04d}_1024")
    ap.add_argument("--align", default="runs/bench/align1024/seed{seed:04d}")
    ap.add_argument("--config", default="scenes/refine_xview.toml")
    ap.add_argument("--out", required=True)
    ap.add_argument("--keep", default="runs/bench/regauge_robust_keep",
                    help="store each subject's caught cameras and points here (seed{S}.npz) and "
                         "reuse them on the next run instead of running the bundle again")
    a = ap.parse_args()
    caught = []
    original = xb.regauge

    def spy(cams, ref, points, *args, **kw):
        if not caught:
            caught.append((dict(cams), dict(ref), np.asarray(points).copy()))
        return original(cams, ref, points, *args, **kw)

    per = {}
    out_path = Path(a.out)
    for seed in _parse_seeds(a.seeds):
        cap, al = REPO / a.capture.format(seed=seed), REPO / a.align.format(seed=seed)
        kept = Path(a.keep) / f"seed{seed:04d}.npz"
        if kept.is_file():
            z = np.load(kept, allow_pickle=False)
            adjusted, ref = ({v: Camera.from_json(str(z[f"{k}_{v}"])) for v in VIEWS}
                             for k in ("adjusted", "ref"))
            X = z["X"]
        else:
            cfg = load_config(REPO / a.config)
            caught.clear()
            xb.regauge = spy
            try:
                with tempfile.TemporaryDirectory() as td:
                    refine_capture(cap / "capture", Path(td) / "run", cfg, progress=False,
                                   align_run=al, stop_after="bundle")
            finally:
                xb.regauge = original
            adjusted, ref, X = caught[0]
            kept.parent.mkdir(parents=True, exist_ok=True)
            np.savez(kept, X=X, **{f"{k}_{v}": c[v].to_json() for k, c in
                                   (("adjusted", adjusted), ("ref", ref)) for v in VIEWS})
        g = head_gauge(al, cap / "truth")
        tv = json.loads((cap / "truth" / "views.json").read_text())
        row = {"aligned": _errors(ref, g, tv), "bundle_own_gauge": _errors(adjusted, g, tv)}
        for mode in xb.REGAUGE_MODES:
            if mode == "auto":
                cams, info = xb.regauge_auto(adjusted, ref, X)
            else:
                cams, info = xb.regauge(adjusted, ref, X, rotation=xb.REGAUGE_ROTATION[mode],
                                        robust=mode == "robust")
            row[mode] = _errors(cams, g, tv)
            row[mode + "_info"] = info
        # the counterfactual: the worst view always left out (ROBUST_DROP_DEG = 0)
        keep_deg, xb.ROBUST_DROP_DEG = xb.ROBUST_DROP_DEG, 0.0
        try:
            cams, info = xb.regauge(adjusted, ref, X, robust=True)
        finally:
            xb.ROBUST_DROP_DEG = keep_deg
        row["worst_left_out"] = _errors(cams, g, tv)
        row["worst_left_out_info"] = info
        per[str(seed)] = row
        print(seed, {k: [e[0] for e in v.values()] for k, v in row.items() if not k.endswith("_info")},
              flush=True)
        rules = [k for k in row if not k.endswith("_info")]
        summary = {k: {"rotation_median_deg": [round(float(np.median([per[s][k][v][0] for s in per])), 3)
                                               for v in VIEWS],
                       "rotation_mean_deg": round(float(np.mean([per[s][k][v][0] for s in per for v in VIEWS])), 3),
                       "rotation_max_deg": round(float(np.max([per[s][k][v][0] for s in per for v in VIEWS])), 3),
                       "centre_median_mm": [round(float(np.median([per[s][k][v][1] for s in per])), 2)
                                            for v in VIEWS]} for k in rules}
        out_path.write_text(json.dumps({"note": __doc__.split("\n\n")[1].replace("\n", " "),
                                        "views": list(VIEWS), "code": _code_state(),
                                        "summary": summary, "per_seed": per}, indent=1))
    for k, v in summary.items():
        print(f"{k:18s} rot median {v['rotation_median_deg']} mean {v['rotation_mean_deg']:.3f} "
              f"max {v['rotation_max_deg']:.3f}  centre median {v['centre_median_mm']}")


if __name__ == "__main__":
    main()
