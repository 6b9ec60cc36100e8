"""How much of a spatially varying shift the cross-view flow reads
(:func:`mitsuface.cross_view.texture_flow`, each of :data:`mitsuface.cross_view.FLOW_SETTINGS`).

    .venv/bin/python benchmarks/flow_shrinkage.py \
        --photo runs/bench/refine_captures/seed0107_1024/capture/front.jpg \
        --labels runs/bench/refine_captures/seed0107_1024/truth/labels_front.png \
        --out benchmarks/results/flow_shrinkage_s28.json

The photo's local contrast (:func:`mitsuface.cross_view.local_contrast`, inside the truth label
map's non-background pixels, σ as in ``pair_terms``) is moved by a smooth random field d (Gaussian
-blurred white noise, rescaled to ``--rms`` px) with b(q) = a(q − d(q)); the true flow g solves
g(p) = d(p + g(p)) (fixed-point iteration). Per field scale (the blur σ, px) and flow setting:
the least-squares gain Σ f·g / Σ g·g of the found flow f on g, and the end-point error |f − g|
(median, 90th percentile) at the pixels 15 px inside the mask where the forward–backward check
passes. Seconds: one forward + backward ``texture_flow`` call, median of ``--repeat`` after one
warm-up (the machine's load is recorded with them).
"""
import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "benchmarks"))


def main(argv=None) -> int:
    import cv2
    from common import machine, write_json
    from mitsuface.cross_view import CONTRAST_SIGMA_PX, FLOW_SETTINGS, local_contrast, texture_flow
    from mitsuface.imageio import load_image
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--photo", required=True, help="a capture photo (e.g. front.jpg)")
    ap.add_argument("--labels", required=True, help="its truth label map (non-zero = head)")
    ap.add_argument("--scales", default="15,40", help="field blur σ values, px")
    ap.add_argument("--rms", type=float, default=2.0, help="field rms, px")
    ap.add_argument("--repeat", type=int, default=3, help="timed calls after a warm-up")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", required=True)
    a = ap.parse_args(argv)
    img = load_image(a.photo)
    lab = cv2.imread(a.labels, cv2.IMREAD_UNCHANGED)
    if lab is None or lab.shape[:2] != img.shape[:2]:
        print(f"mitsuface: '{a.labels}' is missing or not the photo's size", file=sys.stderr)
        return 2
    mask = (lab if lab.ndim == 2 else lab[..., 0]) > 0
    con = local_contrast(img, mask, CONTRAST_SIGMA_PX * img.shape[1] / 512.0)
    h, w = con.shape
    xs, ys = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    inner = cv2.erode(mask.astype(np.uint8), np.ones((31, 31), np.uint8)).astype(bool)
    rng = np.random.default_rng(a.seed)
    rows = []
    for scale in [float(s) for s in a.scales.split(",")]:
        n = rng.standard_normal((h, w, 2)).astype(np.float32)
        d = np.stack([cv2.GaussianBlur(n[..., i], (0, 0), scale) for i in range(2)], -1)
        d *= a.rms / np.std(d[mask])
        b = cv2.remap(con, xs - d[..., 0], ys - d[..., 1], cv2.INTER_LINEAR)
        g = d.copy()
        for _ in range(30):
            g = cv2.remap(d, xs + g[..., 0], ys + g[..., 1], cv2.INTER_LINEAR)
        for st in FLOW_SETTINGS:
            f, ok = texture_flow(con, b, st)   # also the warm-up
            secs = []
            for _ in range(a.repeat):
                t0 = time.perf_counter()
                texture_flow(con, b, st)
                secs.append(time.perf_counter() - t0)
            sel = inner & ok
            e = np.linalg.norm(f[sel] - g[sel], axis=1)
            rows.append({"field_sigma_px": scale, "settings": st,
                         "gain": round(float((f[sel] * g[sel]).sum() / (g[sel] ** 2).sum()), 4),
                         "epe_median_px": round(float(np.median(e)), 4),
                         "epe_p90_px": round(float(np.percentile(e, 90)), 4),
                         "fb_ok_fraction": round(float(ok[inner].mean()), 4),
                         "seconds_median": round(float(np.median(secs)), 3)})
            print(rows[-1], flush=True)
    write_json(a.out, {"benchmark": "flow_shrinkage", "photo": a.photo, "labels": a.labels,
                       "rms_px": a.rms, "image_px": [w, h], "machine": machine(),
                       "loadavg": os.getloadavg(), "rows": rows})
    return 0


if __name__ == "__main__":
    sys.exit(main())
