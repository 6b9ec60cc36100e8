"""§4.2 end to end per view: time and peak memory of project_photons.surrogate_view.

A 1024 px photo (synthetic subject 1, front view, path-traced ambient render, 16 spp) and a
2048² texture, through the pipeline's own function ``surrogate_view`` (what ``mitsuface
surrogate`` runs per view): Seg(I^S) by ray casting the neutral template from the truth camera,
the flow f at 512 px (``compute_flow_at``, f upsampled ×2), I^W = warp_image(photo, f) and
project_photons. Seg(I^R) is an input, as in the pipeline (the align stage writes it to
``RUN/segmentation/<view>_photo.png``): it is computed once here (detect_landmarks +
segment_face, prior = the ray-cast labels) and its time is reported separately.

Timings: a first run (JIT compilation, the 2048² UV raster of the template, which
project_photons then reuses for every view: ``uv_raster_cached``) reported on its own, then the
median of --reps runs. ``cpu_s`` is the process CPU time (user + system, all threads) of one
view: under contention the wall times grow with the load, the CPU time much less; on 2 free
cores the wall time is at least cpu_s / 2. Peak RSS is the process maximum. The load average is
recorded at start and end: the 2 cores are shared with other jobs.

    .venv/bin/python benchmarks/surrogate.py --reps 3
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import machine, peak_rss_mib, write_json  # noqa: E402

STAGES = ("segmentation_s", "flow_s", "warp_s", "projection_s", "total_s", "cpu_s",
          "segmentation_cpu_s", "flow_cpu_s", "warp_cpu_s", "projection_cpu_s")


def main(argv=None) -> int:
    from mitsuface.detect_landmarks import detect_landmarks
    from mitsuface.imageio import linear_to_srgb8
    from mitsuface.project_photons import render_segmentation, surrogate_view, uv_rasterize
    from mitsuface.render import render
    from mitsuface.segment_face import segment_face
    from mitsuface.synth import make_subject, view_camera
    from mitsuface.template import load_template
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--photo", type=int, default=1024)
    ap.add_argument("--texture", type=int, default=2048)
    ap.add_argument("--flow-side", type=int, default=512)
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--out", default="benchmarks/results/surrogate.json")
    a = ap.parse_args(argv)
    res = {"machine": machine(), "photo_px": a.photo, "texture": a.texture,
           "flow_side_px": a.flow_side, "reps": a.reps, "load_average_start": os.getloadavg()}
    t = load_template("makehuman")
    s = make_subject(t, 1, albedo_size=1024)
    _, cam = view_camera("front", 1, a.photo)
    photo8 = linear_to_srgb8(render(s.mesh, s.albedo, cam, "ambient", spp=16))
    t0 = time.perf_counter()
    seg_photo = segment_face(photo8, detect_landmarks(photo8), render_segmentation(t, t.mesh, cam))
    res["photo_segmentation_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    uv_rasterize(t.mesh, a.texture)
    res["uv_raster_s"] = time.perf_counter() - t0
    runs = []
    for rep in range(a.reps + 1):
        c0 = time.process_time()
        _, _, info = surrogate_view(photo8, seg_photo, t, t.mesh, cam, "front", a.texture,
                                    flow_side=a.flow_side)
        info["cpu_s"] = time.process_time() - c0
        print("first" if rep == 0 else f"rep {rep}", {k: info[k] for k in STAGES},
              "mean IoU", info["mean_iou_before"], "->", info["mean_iou_after"], flush=True)
        runs.append(info)
    res["first_run"] = {k: runs[0][k] for k in STAGES}
    res["median"] = {k: float(np.median([r[k] for r in runs[1:]])) for k in STAGES}
    res["total_min_s"] = float(min(r["total_s"] for r in runs[1:]))
    res["total_max_s"] = float(max(r["total_s"] for r in runs[1:]))
    res["iou"] = {k: runs[-1][k] for k in ("iou_before", "iou_after", "scored_classes",
                                            "mean_iou_before", "mean_iou_after",
                                            "mean_iou_after_all_classes")}
    res["peak_rss_mib"] = peak_rss_mib()
    res["load_average_end"] = os.getloadavg()
    res["under_load"] = max(res["load_average_start"][0], res["load_average_end"][0]) > 2.5
    print(f"wrote {write_json(a.out, res)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
