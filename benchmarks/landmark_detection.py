"""MediaPipe FaceLandmarker on synthetic captures: detection rate per view and error vs truth landmarks.

    .venv/bin/python benchmarks/landmark_detection.py --seeds 1-10 --out runs/bench/landmark_detection.json

Each seed is a synthetic subject (mitsuface.synth, 512², 16 spp by default; captures are kept
in --work and reused). Per view: whether a face was found, and the pixel distance between
MediaPipe indices 1 / 61 / 291 / 468 / 473 and the truth nose tip / mouth corners / pupils
(all in front, the near side at 45°). Also the detection time (median over all photos,
after a warm-up).
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import machine, write_json  # noqa: E402  (benchmarks/common.py)

PAIRS = {"nose_tip": 1, "mouth_corner_right": 61, "mouth_corner_left": 291,
         "pupil_right": 468, "pupil_left": 473}
IN_VIEW = {"front": tuple(PAIRS), "left45": ("nose_tip", "mouth_corner_left", "pupil_left"),
           "right45": ("nose_tip", "mouth_corner_right", "pupil_right")}


def main(argv=None) -> int:
    from mitsuface.cli import _parse_seeds
    from mitsuface.detect_landmarks import detect_landmarks
    from mitsuface.synth import synthesize
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="1-10")
    ap.add_argument("--size", type=int, default=512)
    ap.add_argument("--spp", type=int, default=16)
    ap.add_argument("--work", default="runs/bench/landmark_captures")
    ap.add_argument("--out", default="runs/bench/landmark_detection.json")
    args = ap.parse_args(argv)
    seeds = _parse_seeds(args.seeds)
    found = {v: 0 for v in IN_VIEW}
    errors = {v: {n: [] for n in names} for v, names in IN_VIEW.items()}
    times, per_seed = [], {}
    for s in seeds:
        cap = Path(args.work) / f"seed{s:04d}_{args.size}_{args.spp}"
        if not (cap / "truth" / "subject.json").is_file():
            synthesize(s, cap, size=args.size, spp=args.spp, views=tuple(IN_VIEW), progress=False)
        truth = json.loads((cap / "truth" / "landmarks.json").read_text())
        per_seed[s] = {}
        for view, names in IN_VIEW.items():
            photo = cap / "capture" / f"{view}.jpg"
            detect_landmarks(photo)  # warm-up (first call creates the detector)
            t0 = time.perf_counter()
            lm = detect_landmarks(photo)
            times.append(time.perf_counter() - t0)
            per_seed[s][view] = lm is not None
            if lm is None:
                continue
            found[view] += 1
            for n in names:
                xy = np.array(truth["views"][view]["xy"][truth["names"].index(n)])
                errors[view][n].append(float(np.linalg.norm(lm.xy[PAIRS[n]] - xy)))
        print(f"seed {s}: " + ", ".join(f"{v} {'ok' if ok else 'MISSED'}" for v, ok in per_seed[s].items()))
    res = {"machine": machine(), "seeds": seeds, "size": args.size, "spp": args.spp,
           "detection_rate": {v: found[v] / len(seeds) for v in IN_VIEW},
           "error_px": {v: {n: {"median": round(float(np.median(e)), 2), "max": round(float(np.max(e)), 2)}
                            for n, e in errs.items() if e} for v, errs in errors.items()},
           "detect_seconds": {"median": round(float(np.median(times)), 4),
                              "min": round(float(np.min(times)), 4), "max": round(float(np.max(times)), 4)},
           "per_seed": per_seed}
    write_json(args.out, res)
    print(json.dumps({k: res[k] for k in ("detection_rate", "error_px", "detect_seconds")}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
