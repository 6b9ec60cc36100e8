"""Face segmentation (mitsuface.segment_face) vs truth label maps: IoU per class and view.

    .venv/bin/python benchmarks/segmentation.py --seeds 1-10 [--out benchmarks/results/segmentation.json]
    .venv/bin/python benchmarks/segmentation.py --seeds 11-12 --work runs/bench/segment_heldout \
        --out benchmarks/results/segmentation_heldout.json
    .venv/bin/python benchmarks/segmentation.py --seeds 1-3 --views left45,right45 \
        --modes pipeline --out /tmp/seg.json          # a quick subset while iterating

Seeds 1–10 are the development set; 11–12 (``runs/bench/segment_heldout``) are held out: only
reported, never used for a choice.

Each seed is a synthetic subject (mitsuface.synth, 512², 16 spp; captures are cached in --work and
reused) seen at yaw 0 / ±45 / ±90. Two modes, both measured:

* ``pipeline`` — what ``mitsuface align`` (pipeline.align_capture) does: landmarks on every view,
  ``initial_pose`` + ``fit_identity_and_poses`` over the views with landmarks, and per view
  ``segment_face(photo, landmarks, prior=render_seg)`` with ``render_seg`` the segmentation of the
  fitted template head ray-cast from the view's fitted camera; a view without landmarks (the
  ±90 profiles) gets the front camera turned by the nominal ±90° (``yawed_camera``) as its pose
  prior. The priors are cached in ``--priors`` (delete to recompute).
* ``standalone`` — ``mitsuface segment IMAGE`` (no prior: the template projection posed by PnP on
  the landmarks); only for the views where the landmarker finds a face.

Truth = truth_to_seg(labels_<view>). Per mode, view and class: mean IoU over the subjects where
the class is present in the truth or the prediction; the face silhouette (label > 0) IoU; the
prior's own IoU (pipeline); segmentation seconds per image (median; load average recorded).
No truth data enters the method (the truth cameras are not used).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import machine, write_json  # noqa: E402  (benchmarks/common.py)

VIEWS = ("front", "left45", "right45", "left90", "right90")
PROFILE_YAW = {"left90": 90.0, "right90": -90.0}   # as pipeline._PROFILE_YAW


def iou(a: np.ndarray, b: np.ndarray) -> float | None:
    u = (a | b).sum()
    return None if u == 0 else float((a & b).sum() / u)


def pipeline_priors(cap: Path, template, imgs: dict, lms: dict) -> dict:
    """{view: (H, W) uint8 SEG prior} as pipeline.align_capture computes ``render_seg``."""
    from mitsuface.align_rigid import fit_identity_and_poses, initial_pose, yawed_camera
    from mitsuface.camera import Camera
    from mitsuface.segment_face import truth_to_seg
    from mitsuface.synth import label_map
    intr = json.loads((cap / "capture" / "cameras.json").read_text())["views"]
    lv, starts = [], []
    for v in VIEWS:
        if lms[v] is None:
            continue
        c = intr[v]
        K = np.array([[c["fx"], 0, c["cx"]], [0, c["fy"], c["cy"]], [0, 0, 1]], np.float64)
        R, tv = initial_pose(lms[v], template, K)
        h, w = imgs[v].shape[:2]
        lv.append(v)
        starts.append((lms[v], Camera(K, w, h, R, tv)))
    wid, cams, _ = fit_identity_and_poses(starts, template)
    fitted = dict(zip(lv, cams))
    mesh = template.mesh.with_vertices(template.shape(identity=wid).astype(np.float32))
    out = {}
    for v in VIEWS:
        cam = fitted.get(v)
        if cam is None and v in PROFILE_YAW and "front" in fitted:
            cam = yawed_camera(fitted["front"], PROFILE_YAW[v])
        if cam is not None:
            out[v] = truth_to_seg(label_map(template, mesh, cam), template.region_names)
    return out


def main(argv=None) -> int:
    import cv2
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
    ap.add_argument("--priors", default="runs/bench/segment_priors")
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "segmentation.json"))
    ap.add_argument("--views", default=",".join(VIEWS), help="comma-separated subset of " + ",".join(VIEWS))
    ap.add_argument("--modes", default="pipeline,standalone", help="pipeline and/or standalone")
    args = ap.parse_args(argv)
    seeds = _parse_seeds(args.seeds)
    views = tuple(v for v in args.views.split(",") if v)
    modes = tuple(m for m in args.modes.split(",") if m)
    if not views or set(views) - set(VIEWS) or not modes or set(modes) - {"pipeline", "standalone"}:
        ap.error(f"--views must be a subset of {','.join(VIEWS)}, --modes of pipeline,standalone")
    t = load_template("makehuman")
    names = (*SEG_CLASSES[1:], "silhouette")
    scores = {m: {v: {c: [] for c in names} for v in VIEWS} for m in modes}
    prior_scores = {v: {c: [] for c in names} for v in VIEWS}
    per_seed = {}
    times, landmarks_found = [], {v: 0 for v in VIEWS}
    warm = False
    for s in seeds:
        cap = Path(args.work) / f"seed{s:04d}_{args.size}_{args.spp}"
        if not (cap / "truth" / "subject.json").is_file():
            synthesize(s, cap, size=args.size, spp=args.spp, progress=False)
        imgs = {v: load_rgb8(cap / "capture" / f"{v}.jpg") for v in VIEWS}
        lms = {v: detect_landmarks(imgs[v]) for v in VIEWS}
        pfile = Path(args.priors) / f"{cap.name}.npz"
        if pfile.is_file():
            priors = dict(np.load(pfile))
        else:
            priors = pipeline_priors(cap, t, imgs, lms)
            pfile.parent.mkdir(parents=True, exist_ok=True)
            np.savez_compressed(pfile, **priors)
        per_seed[s] = {}
        for v in views:
            truth = truth_to_seg(cv2.imread(str(cap / "truth" / f"labels_{v}.png"), 0), t.region_names)
            landmarks_found[v] += lms[v] is not None
            runs = {}
            if "pipeline" in modes:
                runs["pipeline"] = (lms[v], priors.get(v))
            if "standalone" in modes and lms[v] is not None:
                runs["standalone"] = (lms[v], None)
            for m, (lm, prior) in runs.items():
                if lm is None and prior is None:
                    continue
                if not warm:
                    segment_face(imgs[v], lm, prior)   # warm-up (atlas, imports)
                    warm = True
                t0 = time.perf_counter()
                seg = segment_face(imgs[v], lm, prior)
                times.append(time.perf_counter() - t0)
                for c, name in enumerate(SEG_CLASSES[1:], start=1):
                    x = iou(seg == c, truth == c)
                    if x is not None:
                        scores[m][v][name].append(x)
                scores[m][v]["silhouette"].append(iou(seg > 0, truth > 0))
                per_seed[s][f"{m}/{v}"] = {n: round(scores[m][v][n][-1], 3) for n in
                                           ("silhouette", "brow_left", "brow_right",
                                            "eye_left", "eye_right")
                                           if scores[m][v][n]}
            if v in priors:
                p = priors[v]
                for c, name in enumerate(SEG_CLASSES[1:], start=1):
                    x = iou(p == c, truth == c)
                    if x is not None:
                        prior_scores[v][name].append(x)
                prior_scores[v]["silhouette"].append(iou(p > 0, truth > 0))
        print(f"seed {s}: pipeline silhouette " + ", ".join(
            f"{v} {per_seed[s].get('pipeline/' + v, {}).get('silhouette', float('nan')):.3f}"
            for v in views), flush=True)

    def table(sc):
        return {v: {c: (round(float(np.mean(x)), 3) if x else None) for c, x in d.items()}
                for v, d in sc.items()}
    res = {"machine": machine(), "loadavg": [round(x, 2) for x in os.getloadavg()],
           "timing_note": "segment_seconds measured under load (2 shared cores; loadavg at the end)",
           "seeds": seeds, "views": list(views), "modes": list(modes),
           "size": args.size, "spp": args.spp,
           "mean_iou": {m: table(scores[m]) for m in modes},
           "prior_mean_iou": table(prior_scores),
           "n": {m: {v: {c: len(x) for c, x in d.items()} for v, d in scores[m].items()}
                 for m in modes},
           "min_silhouette_iou": {m: {v: (round(float(np.min(scores[m][v]["silhouette"])), 3)
                                          if scores[m][v]["silhouette"] else None) for v in VIEWS}
                                  for m in modes},
           "landmarks_found": landmarks_found, "per_seed": per_seed,
           "segment_seconds": {"median": round(float(np.median(times)), 3),
                               "min": round(float(np.min(times)), 3),
                               "max": round(float(np.max(times)), 3)}}
    write_json(args.out, res)
    print(json.dumps({k: res[k] for k in ("mean_iou", "segment_seconds", "loadavg")}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
