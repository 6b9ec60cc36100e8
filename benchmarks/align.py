"""§4.1 rigid alignment over synthetic subjects: median rotation / camera-centre / translation error per view.

    .venv/bin/python benchmarks/align.py --seeds 1-10 --data runs/bench-align [--size 512]
        [--method joint crossview]

Subjects come from `mitsuface synth-set` (made if missing; resumable), the alignment from
`pipeline.align_capture` per method (``joint``: joint identity + pose landmark fit, no refinement;
``crossview``: then cross-view texture sliding, `align_rigid.refine_poses_crossview`), each in
its own run folder ``align<seed>-<method>``, errors from `evaluate.evaluate_run`. Writes
benchmarks/results/align.json: per method medians, per seed errors and seconds per capture
(the whole `align_capture`, segmentation and lighting included).
"""
import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import machine, write_json  # noqa: E402


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", default="1-10")
    ap.add_argument("--data", default="runs/bench-align")
    ap.add_argument("--size", type=int, default=512)
    ap.add_argument("--spp", type=int, default=32)
    ap.add_argument("--method", nargs="+", choices=("joint", "crossview"), default=["joint"])
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "align.json"))
    a = ap.parse_args()
    from mitsuface.cli import _parse_seeds
    from mitsuface.evaluate import evaluate_run
    from mitsuface.pipeline import align_capture
    from mitsuface.synth import synthesize
    seeds, root = _parse_seeds(a.seeds), Path(a.data)
    views = ("front", "left45", "right45", "left90", "right90")
    per_method = {}
    for method in a.method:
        per_seed, times = {}, []
        for seed in seeds:
            subj = root / f"seed{seed:04d}"
            if not (subj / "truth" / "subject.json").is_file():
                synthesize(seed, subj, size=a.size, spp=a.spp, progress=False)
            run = root / f"align{seed:04d}-{method}"
            if not (run / "summary.json").is_file():
                t0 = time.perf_counter()
                align_capture(subj, run, refine="none" if method == "joint" else method,
                              progress=False)
                times.append(time.perf_counter() - t0)
            ev = evaluate_run(run, subj / "truth")
            per_seed[seed] = {v: {k: r[k] for k in ("rotation_error_deg", "position_error_mm",
                                                     "translation_error_mm")}
                              for v, r in ev["views"].items()}
            print(method, seed, per_seed[seed], flush=True)
        med = {}
        for v in views:
            rs = [p[v] for p in per_seed.values() if v in p]
            med[v] = {"n_aligned": len(rs), "n_seeds": len(seeds),
                      **{f"{k}_median": float(np.median([r[k] for r in rs])) if rs else None
                         for k in ("rotation_error_deg", "position_error_mm", "translation_error_mm")}}
        per_method[method] = {"median": med, "per_seed": per_seed,
                              "seconds_per_capture_median": float(np.median(times)) if times else None}
        print(method, med, flush=True)
    write_json(a.out, {"machine": machine(), "size": a.size, "spp": a.spp, "seeds": seeds,
                       "methods": per_method})


if __name__ == "__main__":
    main()
