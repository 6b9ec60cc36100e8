"""§4.2 end to end per view: time and peak memory of segmentation + flow + warp + projection.

A 1024 px photo (synthetic subject 1, front view, path-traced ambient render, 16 spp) and a
2048² texture. Per run: Seg(I^S) (project_photons.segment_render of the neutral template from
the truth camera), Seg(I^R) (detect_landmarks + segment_face, prior = the ray-cast labels), the
flow f, I^W = warp_image(photo, f) and project_photons. Flow variants:

* ``flow512``: compute_flow_at(max_side=512), f bilinearly upsampled ×2 (median of --reps runs
  after a warm-up run);
* ``flow_full``: compute_flow at 1024 (--full-reps runs, default 1: it is the slow one).

Stage times are medians over the runs; peak RSS is the process maximum after the runs (the
process also holds the template and the Dr.Jit/LLVM JIT). Machine: 2 shared cores, other load.

    .venv/bin/python benchmarks/surrogate.py --reps 3
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import machine, peak_rss_mib, write_json  # noqa: E402


def one_view(photo8, t, cam, texture_size, flow_side):
    from mitsuface.detect_landmarks import detect_landmarks
    from mitsuface.imageio import srgb_decode
    from mitsuface.project_photons import (class_iou, project_photons, render_segmentation,
                                           segment_render)
    from mitsuface.segment_face import segment_face
    from mitsuface import warp_flow as wf
    import cv2
    ts = {}
    t0 = time.perf_counter()
    seg_render, src = segment_render(t, t.mesh, cam)
    ts["render_segmentation_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    seg_photo = segment_face(photo8, detect_landmarks(photo8), render_segmentation(t, t.mesh, cam))
    ts["photo_segmentation_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    f = (wf.compute_flow(seg_photo, seg_render) if flow_side is None
         else wf.compute_flow_at(seg_photo, seg_render, flow_side))
    ts["flow_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    warped = wf.warp_image(srgb_decode(photo8 / 255.0).astype(np.float32), f)
    ts["warp_s"] = time.perf_counter() - t0
    prev = cv2.resize(t.albedo.astype(np.float32), (texture_size, texture_size),
                      interpolation=cv2.INTER_AREA)
    t0 = time.perf_counter()
    project_photons(warped, t.mesh, cam, texture_size, prev, p=4.0)
    ts["projection_s"] = time.perf_counter() - t0
    ts["total_s"] = sum(ts.values())
    after = class_iou(wf.warp_labels(seg_photo, f), seg_render)
    return ts, {"render_segmentation": src, "mean_iou_after": float(np.mean(list(after.values())))}


def main(argv=None) -> int:
    from mitsuface.imageio import linear_to_srgb8
    from mitsuface.render import render
    from mitsuface.synth import make_subject, view_camera
    from mitsuface.template import load_template
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--photo", type=int, default=1024)
    ap.add_argument("--texture", type=int, default=2048)
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--full-reps", type=int, default=1)
    ap.add_argument("--out", default="benchmarks/results/surrogate.json")
    a = ap.parse_args(argv)
    t = load_template("makehuman")
    s = make_subject(t, 1, albedo_size=1024)
    _, cam = view_camera("front", 1, a.photo)
    photo8 = linear_to_srgb8(render(s.mesh, s.albedo, cam, "ambient", spp=16))
    res = {"machine": machine(), "photo_px": a.photo, "texture": a.texture,
           "note": "2 shared cores under other load: timings are noisy"}
    for name, side, reps in (("flow512", 512, a.reps), ("flow_full", None, a.full_reps)):
        if name == "flow512":
            one_view(photo8, t, cam, a.texture, side)  # warm-up (JIT, landmarker, atlas)
        runs = []
        for _ in range(reps):
            ts, q = one_view(photo8, t, cam, a.texture, side)
            runs.append(ts)
            print(name, {k: round(v, 2) for k, v in ts.items()}, q, flush=True)
        res[name] = {"flow_side_px": side or a.photo, "reps": reps, **q,
                     **{k: float(np.median([r[k] for r in runs])) for k in runs[0]},
                     "total_min_s": float(min(r["total_s"] for r in runs)),
                     "total_max_s": float(max(r["total_s"] for r in runs)),
                     "peak_rss_mib_so_far": peak_rss_mib()}
    res["peak_rss_mib"] = peak_rss_mib()
    print(f"wrote {write_json(a.out, res)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
