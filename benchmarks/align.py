"""§4.1 rigid alignment over synthetic subjects: median rotation / camera-centre / translation error per view.

    .venv/bin/python benchmarks/align.py --seeds 1-12 --held-out 11,12 \\
        --data runs/bench/segment_captures runs/bench/landmark_captures --pattern 'seed{seed:04d}_512_16' \\
        --runs runs/align_bench --method joint dense

Subjects: for each seed the first ``--data`` root holding ``--pattern`` (made with
`mitsuface synth` in the first root if none does; resumable). Alignment: `pipeline.align_capture`
per method, each in its own run folder ``<runs>/align<seed>-<method>``:

* ``joint``: joint identity + pose landmark fit only (``dense=False``), the baseline;
* ``dense``: then the landmark-free region alignment (`align_rigid.refine_poses_regions`,
  ``dense=True``, the `align_capture` default);
* ``crossview``: joint fit + cross-view texture sliding (`align_rigid.refine_poses_crossview`).

Errors from `evaluate.evaluate_run`: ``rotation_error_deg`` (geodesic), ``position_error_mm``
(camera centre in the head frame, ≈ rotation error × distance) and ``translation_error_mm``
(|t − t_true|: the head origin in the camera frame), each also ``*_head_aligned``: the camera
moved into the truth head frame by `evaluate.head_gauge` (rigid map of the fitted head's face crop
onto the truth's; the two heads' frames need not coincide). Existing run folders are re-evaluated,
not re-aligned (``run_made_utc`` says when each was made). Writes benchmarks/results/align.json:
per method medians over the non-held-out seeds (``median``) and over the held-out ones
(``median_held_out``), per seed errors, seconds per capture (the whole `align_capture`,
segmentation and lighting included) and the load average (timings "under load" when > 2.5).
"""
import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import machine, write_json  # noqa: E402

METHODS = {"joint": dict(refine="none", dense=False), "dense": dict(refine="none", dense=True),
           "crossview": dict(refine="crossview", dense=False)}
ERRORS = ("rotation_error_deg", "position_error_mm", "translation_error_mm",
          "rotation_error_deg_head_aligned", "position_error_mm_head_aligned",
          "translation_error_mm_head_aligned")
VIEWS = ("front", "left45", "right45", "left90", "right90")


def medians(per_seed: dict, seeds) -> dict:
    med = {}
    for v in VIEWS:
        rs = [per_seed[s][v] for s in seeds if s in per_seed and v in per_seed[s]]
        med[v] = {"n_aligned": len(rs), "n_seeds": len(seeds),
                  **{f"{k}_median": float(np.median([r[k] for r in rs])) if rs and all(k in r for r in rs)
                     else None for k in ERRORS}}
    return med


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", default="1-10")
    ap.add_argument("--held-out", default="", help="seeds reported apart (not used for choices)")
    ap.add_argument("--data", nargs="+", default=["runs/bench-align"])
    ap.add_argument("--pattern", default="seed{seed:04d}")
    ap.add_argument("--runs", default=None, help="folder of the align runs (default: first --data)")
    ap.add_argument("--size", type=int, default=512)
    ap.add_argument("--spp", type=int, default=32)
    ap.add_argument("--method", nargs="+", choices=tuple(METHODS), default=["joint", "dense"])
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "align.json"))
    a = ap.parse_args()
    from mitsuface.cli import _parse_seeds
    from mitsuface.evaluate import evaluate_run
    from mitsuface.pipeline import align_capture
    from mitsuface.synth import synthesize
    seeds = _parse_seeds(a.seeds)
    held = set(_parse_seeds(a.held_out)) if a.held_out else set()
    roots = [Path(d) for d in a.data]
    runs = Path(a.runs) if a.runs else roots[0]
    per_method, loads = {}, []
    for method in a.method:
        per_seed, times, sources, made = {}, [], {}, {}
        for seed in seeds:
            name = a.pattern.format(seed=seed)
            subj = next((r / name for r in roots if (r / name / "truth" / "subject.json").is_file()),
                        roots[0] / name)
            if not (subj / "truth" / "subject.json").is_file():
                synthesize(seed, subj, size=a.size, spp=a.spp, progress=False)
            sources[seed] = str(subj)
            run = runs / f"align{seed:04d}-{method}"
            if not (run / "summary.json").is_file():
                align_capture(subj, run, progress=False, **METHODS[method])
                loads.append(os.getloadavg()[0])
            # align_capture's own wall time (also for runs made by an earlier invocation)
            times.append(json.loads((run / "summary.json").read_text())["seconds"])
            ev = evaluate_run(run, subj / "truth")
            per_seed[seed] = {v: {k: r[k] for k in ERRORS if k in r} for v, r in ev["views"].items()}
            made[seed] = time.strftime("%Y-%m-%d %H:%M", time.gmtime((run / "summary.json").stat().st_mtime))
            print(method, seed, per_seed[seed], flush=True)
        tune = [s for s in seeds if s not in held]
        per_method[method] = {"median": medians(per_seed, tune),
                              "median_held_out": medians(per_seed, sorted(held)) if held else None,
                              "per_seed": per_seed, "subjects": sources,
                              "run_made_utc": made,
                              "seconds_per_capture_median": float(np.median(times)) if times else None}
        print(method, per_method[method]["median"], flush=True)
    # load average after each new run (the current one when every run was already there)
    la = float(np.median(loads)) if loads else os.getloadavg()[0]
    write_json(a.out, {"machine": machine(), "size": a.size, "spp": a.spp, "seeds": seeds,
                       "held_out": sorted(held), "loadavg_1min_median": la,
                       "under_load": bool(la > 2.5), "methods": per_method})


if __name__ == "__main__":
    main()
