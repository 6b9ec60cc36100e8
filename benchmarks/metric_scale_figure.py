"""docs/metric_scale.png: the stereo cost C(s) of mitsuface.metric_scale, per view, for one subject.

    .venv/bin/python benchmarks/metric_scale_figure.py --seed 22 \\
        --run runs/bench/metric_scale/seeds21-25/seed0022 \\
        --stereo runs/bench/stereo_captures/seed0022_512

Uses the run's unscaled poses (``metric_scale.json``) and unscaled fitted head, so the curves are
the ones the estimate saw; marks each view's minimiser, the estimate (median) and the true scale
(similarity of the unscaled fitted face crop onto the truth's). Left: the main photo with the
compared pixels; right: C(s) normalised by its minimum.
"""
import argparse
import json
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seed", type=int, default=22)
    ap.add_argument("--run", default="runs/bench/metric_scale/seeds21-25/seed0022")
    ap.add_argument("--stereo", default="runs/bench/stereo_captures/seed0022_512")
    ap.add_argument("--out", default=str(REPO / "docs" / "metric_scale.png"))
    a = ap.parse_args()
    import cv2
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from mitsuface.camera import Camera
    from mitsuface.detect_landmarks import load_rgb8
    from mitsuface.evaluate import align_rigid_landmarks, face_crop, load_mesh_file
    from mitsuface.metric_scale import stereo_cost, stereo_view
    from mitsuface.template import load_template
    run, cap = REPO / a.run, REPO / a.stereo
    rec = json.loads((run / "metric_scale.json").read_text())
    ident = json.loads((run / "identity.json").read_text())
    t = load_template("makehuman")
    w = np.asarray(ident["identity"], np.float32)
    head = t.mesh.with_vertices(t.shape(identity=w).astype(np.float32))     # unscaled
    truth = np.asarray(load_mesh_file(cap / "truth" / "mesh.ply").vertices, np.float64)
    crop = face_crop(truth, truth[np.argmax(truth[:, 2])])
    s_true = align_rigid_landmarks(np.asarray(head.vertices, np.float64)[crop], truth[crop], scale=True)[2]
    grid = np.arange(0.90, 1.10 + 1e-9, 0.0025)
    views = rec["stereo_views"]
    fig, axes = plt.subplots(1, len(views) + 1, figsize=(3.2 * (len(views) + 1), 3.2))
    for i, v in enumerate(views):
        cam = Camera.from_json(json.dumps(rec["unscaled_poses"][v]))
        segf = run / "segmentation" / f"{v}_photo.png"
        face = cv2.imread(str(segf), cv2.IMREAD_UNCHANGED) > 0
        sv = stereo_view(load_rgb8(cap / "capture" / f"{v}.jpg"), load_rgb8(cap / "capture" / f"{v}_stereo.jpg"),
                         head, cam, face, rec["baseline_m"])
        c = stereo_cost(sv, grid)
        ax = axes[i + 1]
        ax.plot(grid, c / c.min(), color="C0")
        sk = rec["views"][i].get("s_view")
        if sk is not None:
            ax.axvline(sk, color="C0", ls=":", label=f"this view {sk:.4f}")
        ax.axvline(rec["scale"], color="C1", label=f"estimate {rec['scale']:.4f}")
        ax.axvline(s_true, color="k", ls="--", label=f"truth {s_true:.4f}")
        ax.set_title(v)
        ax.set_xlabel("scale s (true / fitted)")
        if i == 0:
            ax.set_ylabel("C(s) / min C")
        ax.legend(fontsize=7)
        if i == 0:
            img = sv.photo.copy()
            img[sv.mask] = 0.6 * img[sv.mask] + 0.4 * np.array([0.1, 0.9, 0.2])
            axes[0].imshow(img)
            axes[0].set_title(f"seed {a.seed} {v}: compared pixels")
            axes[0].axis("off")
    fig.suptitle("dual-camera metric scale: disparity f·B/(s·z) of the aligned head warps the second image")
    fig.tight_layout()
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(a.out, dpi=90)
    print(f"wrote {a.out}: estimate {rec['scale']:.4f}, truth {s_true:.4f}", file=sys.stderr)


if __name__ == "__main__":
    main()
