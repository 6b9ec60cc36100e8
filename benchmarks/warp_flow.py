"""§4.2 segmentation flow (mitsuface.warp_flow): EPE on known warps and photo→render IoU.

(a) Known warps: procedural face labels (warp_flow.synthetic_labels) warped by random smooth
    fields (harmonic and Gaussian-bump kinds, max |g| = --max-px at --size); end-point error of
    compute_flow inside the face (median, p90), with and without the Laplace post-process.
(b) Real pipeline inputs: segment_face of a synthetic subject's capture/<view>.jpg (the photo) vs
    the truth-camera render of the *neutral template*'s regions (truth_to_seg), i.e. the aligned
    template render. Per-class IoU of warp_labels(seg_photo, f) vs seg_render before/after, and the
    time per flow. Captures are shared with benchmarks/segmentation.py (--work).

    .venv/bin/python benchmarks/warp_flow.py --seeds 1-5 --fields 4
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import machine, peak_rss_mib, write_json  # noqa: E402
from segmentation import iou, template_prior  # noqa: E402

VIEWS = ("front", "left45", "right45")


def stats(x) -> dict:
    x = np.asarray(x, np.float64)
    return {"median": float(np.median(x)), "p90": float(np.percentile(x, 90)),
            "min": float(x.min()), "max": float(x.max()), "n": int(x.size)}


def known_warps(size: int, n: int, max_px: float) -> dict:
    from dataclasses import replace
    from mitsuface import warp_flow as wf
    out = {}
    for kind in ("harmonic", "bumps"):
        med, p90, med_nl, p90_nl, times = [], [], [], [], []
        for seed in range(n):
            g = wf.smooth_flow(size, max_px, seed, kind)
            photo, render = wf.synthetic_labels(size), wf.synthetic_labels(size, g)
            t0 = time.perf_counter()
            f0 = wf.optimise_flow(photo, render, wf.FlowParams())
            t1 = time.perf_counter()
            f = wf.laplace_postprocess(f0, photo)
            times.append([t1 - t0, time.perf_counter() - t1])
            face = render > 0
            for ff, m, p in ((f, med, p90), (f0, med_nl, p90_nl)):
                e = np.linalg.norm(ff - g, axis=2)[face]
                m.append(float(np.median(e)))
                p.append(float(np.percentile(e, 90)))
            print(f"{kind} seed {seed}: EPE median {med[-1]:.3f} p90 {p90[-1]:.3f} "
                  f"(no_laplace {med_nl[-1]:.3f}) {times[-1][0]:.1f}+{times[-1][1]:.2f} s", flush=True)
        out[kind] = {"epe_median_px": stats(med), "epe_p90_px": stats(p90),
                     "no_laplace_epe_median_px": stats(med_nl),
                     "no_laplace_epe_p90_px": stats(p90_nl),
                     "time_opt_s": stats([t[0] for t in times]),
                     "time_laplace_s": stats([t[1] for t in times])}
    return out


def photo_vs_render(seeds, size: int, spp: int, work: str) -> dict:
    import cv2  # noqa: F401
    from mitsuface.camera import Camera
    from mitsuface.detect_landmarks import detect_landmarks, load_rgb8
    from mitsuface.segment_face import SEG_CLASSES, segment_face
    from mitsuface.synth import synthesize
    from mitsuface.template import load_template
    from mitsuface import warp_flow as wf
    t = load_template("makehuman")
    per = {v: {"before": [], "after": [], "after_shared": []} for v in VIEWS}
    cls = {n: {"before": [], "after": []} for n in SEG_CLASSES[1:]}
    only_render = {n: 0 for n in SEG_CLASSES[1:]}
    times = []
    for s in seeds:
        cap = Path(work) / f"seed{s:04d}_{size}_{spp}"
        if not (cap / "truth" / "subject.json").is_file():
            synthesize(s, cap, size=size, spp=spp, progress=False)
        views = json.loads((cap / "truth" / "views.json").read_text())
        for v in VIEWS:
            img = load_rgb8(cap / "capture" / f"{v}.jpg")
            seg_render = template_prior(t, Camera.from_json(views[v]["camera"]))
            seg_photo = segment_face(img, detect_landmarks(img), None)
            wf.compute_flow(seg_photo[:64, :64], seg_render[:64, :64]) if not times else None  # JIT warm-up
            t0 = time.perf_counter()
            f = wf.compute_flow(seg_photo, seg_render)
            times.append(time.perf_counter() - t0)
            warped = wf.warp_labels(seg_photo, f)
            present = [c for c in range(1, len(SEG_CLASSES)) if (seg_render == c).any()]
            shared = [c for c in present if (seg_photo == c).any()]
            for c in present:
                if c not in shared:
                    only_render[SEG_CLASSES[c]] += 1
            for key, sp in (("before", seg_photo), ("after", warped)):
                ious = {c: iou(sp == c, seg_render == c) for c in present}
                per[v][key].append(float(np.mean(list(ious.values()))))
                for c, x in ious.items():
                    cls[SEG_CLASSES[c]][key].append(x)
            per[v]["after_shared"].append(float(np.mean([iou(warped == c, seg_render == c) for c in shared])))
            print(f"seed {s} {v}: mean IoU before {per[v]['before'][-1]:.3f} after "
                  f"{per[v]['after'][-1]:.3f} (classes in both maps {per[v]['after_shared'][-1]:.3f})  "
                  f"{times[-1]:.1f} s", flush=True)
    return {"views": {v: {k: stats(x) for k, x in d.items()} for v, d in per.items()},
            "per_class": {n: {k: stats(x) for k, x in d.items() if x} for n, d in cls.items() if d["after"]},
            "class_in_render_only_count": {n: k for n, k in only_render.items() if k},
            "note": "mean IoU is over the classes present in the render's segmentation; a class the "
                    "photo's segmentation lacks scores 0 whatever the flow (after_shared leaves those out)",
            "mean_iou_after": float(np.mean([x for d in per.values() for x in d["after"]])),
            "mean_iou_after_shared": float(np.mean([x for d in per.values() for x in d["after_shared"]])),
            "mean_iou_before": float(np.mean([x for d in per.values() for x in d["before"]])),
            "time_per_flow_s": stats(times)}


def main(argv=None) -> int:
    from mitsuface.cli import _parse_seeds
    from mitsuface.warp_flow import FlowParams
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="1-5")
    ap.add_argument("--size", type=int, default=512)
    ap.add_argument("--spp", type=int, default=16)
    ap.add_argument("--fields", type=int, default=4, help="random fields per kind in (a)")
    ap.add_argument("--max-px", type=float, default=25.0, help="max |g| in (a), pixels")
    ap.add_argument("--skip", choices=("known", "photo"), default=None)
    ap.add_argument("--work", default="runs/bench/segment_captures")
    ap.add_argument("--out", default="benchmarks/results/warp_flow.json")
    args = ap.parse_args(argv)
    res = {"machine": machine(), "size": args.size, "params": FlowParams().__dict__}
    if args.skip != "known":
        res["known_warps"] = {"max_px": args.max_px, **known_warps(args.size, args.fields, args.max_px)}
    if args.skip != "photo":
        res["photo_vs_template_render"] = {"seeds": args.seeds, "spp": args.spp,
                                           **photo_vs_render(_parse_seeds(args.seeds), args.size,
                                                             args.spp, args.work)}
    res["peak_rss_mib"] = peak_rss_mib()
    print(f"wrote {write_json(args.out, res)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
