"""Face segmentation (mitsuface.segment_face) vs truth label maps: IoU per class and view.

    .venv/bin/python benchmarks/segmentation.py --seeds 1-10 --out runs/bench/segmentation.json

Each seed is a synthetic subject (mitsuface.synth, 512², 16 spp; captures are cached in --work and
reused) seen at yaw 0 / ±45 / ±90. Landmarks come from detect_landmarks. For ±90 views, and
whenever the landmarker finds no face, the prior is the segmentation of the *neutral template*
ray-cast from the truth camera (what the align stage passes). Truth = truth_to_seg(labels_<view>).
Per view and class: mean IoU over the subjects where the class is present in the truth or the
prediction; the face silhouette (label > 0) IoU; segmentation seconds per image (median).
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

VIEWS = ("front", "left45", "right45", "left90", "right90")


def iou(a: np.ndarray, b: np.ndarray) -> float | None:
    u = (a | b).sum()
    return None if u == 0 else float((a & b).sum() / u)


def template_prior(template, cam) -> np.ndarray:
    from mitsuface.render import raycast
    from mitsuface.segment_face import truth_to_seg
    fid = raycast(template.mesh, cam)["face_id"]
    reg = np.full(fid.shape, 255, np.uint8)
    reg[fid >= 0] = template.region[fid[fid >= 0]]
    return truth_to_seg(reg, template.region_names)


def main(argv=None) -> int:
    import cv2
    from mitsuface.camera import Camera
    from mitsuface.cli import _parse_seeds
    from mitsuface.detect_landmarks import detect_landmarks, load_rgb8
    from mitsuface.segment_face import SEG_CLASSES, segment_face, truth_to_seg
    from mitsuface.synth import synthesize
    from mitsuface.template import load_template
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="1-10")
    ap.add_argument("--size", type=int, default=512)
    ap.add_argument("--spp", type=int, default=16)
    ap.add_argument("--work", default="runs/bench/segment_captures")
    ap.add_argument("--out", default="runs/bench/segmentation.json")
    args = ap.parse_args(argv)
    seeds = _parse_seeds(args.seeds)
    t = load_template("makehuman")
    scores = {v: {c: [] for c in (*SEG_CLASSES[1:], "silhouette")} for v in VIEWS}
    times, path_used = [], {v: {"landmarks": 0, "prior": 0} for v in VIEWS}
    for s in seeds:
        cap = Path(args.work) / f"seed{s:04d}_{args.size}_{args.spp}"
        if not (cap / "truth" / "subject.json").is_file():
            synthesize(s, cap, size=args.size, spp=args.spp, progress=False)
        views = json.loads((cap / "truth" / "views.json").read_text())
        for v in VIEWS:
            img = load_rgb8(cap / "capture" / f"{v}.jpg")
            truth = truth_to_seg(cv2.imread(str(cap / "truth" / f"labels_{v}.png"), 0), t.region_names)
            lm = None if v.endswith("90") else detect_landmarks(img)
            prior = None
            if lm is None:
                prior = template_prior(t, Camera.from_json(views[v]["camera"]))
            path_used[v]["prior" if lm is None else "landmarks"] += 1
            segment_face(img, lm, prior) if not times else None   # warm-up (atlas, imports)
            t0 = time.perf_counter()
            seg = segment_face(img, lm, prior)
            times.append(time.perf_counter() - t0)
            for c, name in enumerate(SEG_CLASSES[1:], start=1):
                x = iou(seg == c, truth == c)
                if x is not None:
                    scores[v][name].append(x)
            scores[v]["silhouette"].append(iou(seg > 0, truth > 0))
        print(f"seed {s}: silhouette " + ", ".join(f"{v} {scores[v]['silhouette'][-1]:.3f}" for v in VIEWS),
              flush=True)
    table = {v: {c: (round(float(np.mean(x)), 3) if x else None) for c, x in sc.items()}
             for v, sc in scores.items()}
    res = {"machine": machine(), "seeds": seeds, "size": args.size, "spp": args.spp,
           "mean_iou": table, "n": {v: {c: len(x) for c, x in sc.items()} for v, sc in scores.items()},
           "min_silhouette_iou": {v: round(float(np.min(scores[v]["silhouette"])), 3) for v in VIEWS},
           "path_used": path_used,
           "segment_seconds": {"median": round(float(np.median(times)), 3),
                               "min": round(float(np.min(times)), 3), "max": round(float(np.max(times)), 3)}}
    write_json(args.out, res)
    print(json.dumps({k: res[k] for k in ("mean_iou", "segment_seconds")}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
