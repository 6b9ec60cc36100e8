"""Diagnosis: how accurately does the dual camera's disparity show the face's relief?

    .venv/bin/python benchmarks/stereo_disparity_diag.py --seeds 21-25 \\
        --capture 'runs/bench/stereo_captures/seed{seed:04d}_512' \\
        --out benchmarks/results/stereo_disparity_diag.json

Question behind it: two views turned about one axis (front, 45°) leave the relief and the
relative rotation in a soft trade-off (:mod:`mitsuface.xview_bundle`); the second image of each
view (baseline B = 12 mm) could fix the relief if its per-pixel disparity were accurate to about
1–2 % of the relief's disparity range (≈ 3–5 px at 512 px). For each view the truth mesh is
ray-cast from the truth camera (truth depth z → disparity d = f_x B / z), and DIS flow
(:func:`mitsuface.cross_view.texture_flow`, local contrast as in :mod:`mitsuface.metric_scale`)
from the main image to the second one, pre-shifted (a) by the constant median disparity or (b) by
the truth disparity map itself (the best any mesh could pre-warp with), gives the estimate. Per
view: median and MAD of the error (px), the least-squares slope of estimated on true disparity
(1 = relief right; the relief scale error is slope − 1), the vertical flow's median / MAD.
Reads truth: a diagnosis only.
"""
import argparse
import json
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
VIEWS = ("front", "left45", "right45")


def measure(cap: Path, view: str, prewarp: str, settings: str) -> dict:
    import cv2
    from mitsuface.camera import Camera
    from mitsuface.cross_view import local_contrast, texture_flow
    from mitsuface.detect_landmarks import load_rgb8
    from mitsuface.evaluate import load_mesh_file
    from mitsuface.render import raycast
    B = json.loads((cap / "capture" / "cameras.json").read_text())["stereo"]["baseline_m"]
    cam = Camera.from_json(json.loads((cap / "truth" / "views.json").read_text())[view]["camera"])
    a = load_rgb8(cap / "capture" / f"{view}.jpg").astype(np.float32) / 255
    b = load_rgb8(cap / "capture" / f"{view}_stereo.jpg").astype(np.float32) / 255
    rc = raycast(load_mesh_file(cap / "truth" / "mesh.ply"), cam)
    hit = rc["mask"]
    z = np.full(hit.shape, np.nan)
    z[hit] = cam.to_camera(rc["position"][hit].astype(np.float64))[:, 2]
    d_true = cam.fx * B / z
    m = cv2.erode(hit.astype(np.uint8), np.ones((15, 15), np.uint8)).astype(bool)
    d0 = float(np.nanmedian(d_true[m]))
    h, w = hit.shape
    xs, ys = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    dpre = (np.where(hit, np.nan_to_num(d_true, nan=d0), d0) if prewarp == "truth"
            else np.full(hit.shape, d0)).astype(np.float32)
    # the second camera sees a point d px further left: b(x − d(x)) ≈ a(x)
    b0 = cv2.remap(b, xs - dpre, ys, cv2.INTER_CUBIC, borderMode=cv2.BORDER_REPLICATE)
    g, ok = texture_flow(local_contrast(a, hit, 3.0), local_contrast(b0, hit, 3.0), settings)
    sel = m & ok
    d_est = cv2.remap(dpre, xs + g[..., 0], ys + g[..., 1], cv2.INTER_LINEAR) - g[..., 0]
    e = (d_est - d_true)[sel]
    slope = np.linalg.lstsq(np.stack([d_true[sel], np.ones(sel.sum())], 1), d_est[sel], rcond=None)[0][0]
    gy = g[..., 1][sel]
    return {"pixels": int(sel.sum()), "disparity_median_px": round(d0, 3),
            "disparity_p5_p95_px": [round(float(np.nanpercentile(d_true[m], q)), 3) for q in (5, 95)],
            "error_median_px": round(float(np.median(e)), 4),
            "error_mad_px": round(float(np.median(np.abs(e - np.median(e)))), 4),
            "relief_slope": round(float(slope), 4),
            "vertical_median_px": round(float(np.median(gy)), 4),
            "vertical_mad_px": round(float(np.median(np.abs(gy - np.median(gy)))), 4)}


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", default="21-25")
    ap.add_argument("--capture", default="runs/bench/stereo_captures/seed{seed:04d}_512")
    ap.add_argument("--flow", default="medium", help="texture_flow settings (medium, fine)")
    ap.add_argument("--out", default=str(REPO / "benchmarks" / "results" / "stereo_disparity_diag.json"))
    a = ap.parse_args()
    from mitsuface.cli import _parse_seeds
    rows = []
    for seed in _parse_seeds(a.seeds):
        cap = REPO / a.capture.format(seed=seed)
        for pre in ("constant", "truth"):
            for v in VIEWS:
                r = {"seed": seed, "view": v, "prewarp": pre, **measure(cap, v, pre, a.flow)}
                print(json.dumps(r), flush=True)
                rows.append(r)
    summ = {}
    for pre in ("constant", "truth"):
        rs = [r for r in rows if r["prewarp"] == pre]
        summ[pre] = {"relief_slope_abs_error_median": round(float(np.median([abs(r["relief_slope"] - 1) for r in rs])), 4),
                     "relief_slope_range": [min(r["relief_slope"] for r in rs), max(r["relief_slope"] for r in rs)],
                     "error_mad_px_median": round(float(np.median([r["error_mad_px"] for r in rs])), 4),
                     "error_median_abs_px_median": round(float(np.median([abs(r["error_median_px"]) for r in rs])), 4)}
    Path(a.out).write_text(json.dumps({"seeds": a.seeds, "flow": a.flow, "summary": summ, "rows": rows}, indent=1))
    print(json.dumps(summ, indent=1))


if __name__ == "__main__":
    main()
