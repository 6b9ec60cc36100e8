"""Pictures of the segmentation against the truth (docs/segment_*.png), from benchmarks/segmentation.py's cache.

    .venv/bin/python benchmarks/segmentation_figures.py

* docs/segment_45_features.png — left45 of seeds 4 and 9 (worst far-side brow): photo, truth,
  the align prior (fitted head at the fitted pose), segment_face with refine=False and the
  final result; white = truth outlines.
* docs/segment_profile_prior.png — right90 of seed 2 and left90 of seed 5: the pose prior of
  the align stage (front camera turned by 90°), after register_prior, and the final result.
* docs/segment_mirror_lips.png — right45 of seed 8 with the given (under-turned) landmarks and
  after the mirror check; left45 of seed 8 lips before/after align_lips.
"""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def _tile(img, seg, truth, box, title, scale=2):
    import cv2
    from mitsuface.segment_face import colourise
    y0, y1, x0, x1 = box
    vis = (img if seg is None else colourise(seg, img, 0.5))[y0:y1, x0:x1]
    vis = cv2.resize(vis, None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)
    for c in range(1, 10):
        m = cv2.resize((truth[y0:y1, x0:x1] == c).astype(np.uint8) if c > 1 else
                       (truth[y0:y1, x0:x1] > 0).astype(np.uint8), None, fx=scale, fy=scale,
                       interpolation=cv2.INTER_NEAREST)
        cnts, _ = cv2.findContours(m, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        cv2.drawContours(vis, cnts, -1, (255, 255, 255), 1)
    vis = np.ascontiguousarray(vis)
    cv2.putText(vis, title, (6, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 0), 2)
    return vis


def main() -> int:
    import cv2
    from mitsuface.detect_landmarks import detect_landmarks, load_rgb8
    from mitsuface.segment_face import align_lips, register_prior, segment_face, truth_to_seg
    from mitsuface.template import load_template
    t = load_template("makehuman")
    caps, priors = ROOT / "runs/bench/segment_captures", ROOT / "runs/bench/segment_priors"

    def load(seed, view):
        cap = caps / f"seed{seed:04d}_512_16"
        img = load_rgb8(cap / "capture" / f"{view}.jpg")
        truth = truth_to_seg(cv2.imread(str(cap / "truth" / f"labels_{view}.png"), 0), t.region_names)
        return img, truth, np.load(priors / f"{cap.name}.npz")[view]

    rows = []
    for seed in (4, 9):
        img, truth, prior = load(seed, "left45")
        lm = detect_landmarks(img)
        ys, xs = np.nonzero(truth > 1)
        box = (max(ys.min() - 15, 0), ys.max() + 15, max(xs.min() - 25, 0), xs.max() + 15)
        rows.append(np.concatenate([
            _tile(img, None, truth, box, f"seed {seed} left45"),
            _tile(img, prior, truth, box, "align prior"),
            _tile(img, segment_face(img, lm, prior, refine=False), truth, box, "no refine"),
            _tile(img, segment_face(img, lm, prior), truth, box, "final")], 1))
    w = max(r.shape[1] for r in rows)
    out = np.concatenate([np.pad(r, ((0, 0), (0, w - r.shape[1]), (0, 0))) for r in rows], 0)
    (ROOT / "docs").mkdir(exist_ok=True)
    out = cv2.resize(out, (out.shape[1] * 7 // 10, out.shape[0] * 7 // 10), interpolation=cv2.INTER_AREA)
    cv2.imwrite(str(ROOT / "docs" / "segment_45_features.png"), out[..., ::-1],
                [cv2.IMWRITE_PNG_COMPRESSION, 9])

    rows = []
    for seed, view in ((2, "right90"), (5, "left90")):
        img, truth, prior = load(seed, view)
        box = (0, img.shape[0], 0, img.shape[1])
        rows.append(np.concatenate([
            _tile(img, prior, truth, box, f"seed {seed} {view}: pose prior", 1),
            _tile(img, register_prior(img, prior), truth, box, "registered", 1),
            _tile(img, segment_face(img, None, prior), truth, box, "final", 1)], 1))
    out = np.concatenate(rows, 0)
    out = cv2.resize(out, (out.shape[1] * 3 // 5, out.shape[0] * 3 // 5), interpolation=cv2.INTER_AREA)
    cv2.imwrite(str(ROOT / "docs" / "segment_profile_prior.png"), out[..., ::-1],
                [cv2.IMWRITE_PNG_COMPRESSION, 9])
    # mirror check (seed 8 right45: MediaPipe's face under-turned) and the lips on the mouth line
    img, truth, prior = load(8, "right45")
    lm = detect_landmarks(img)
    box = (0, img.shape[0], 60, img.shape[1])
    row1 = np.concatenate([
        _tile(img, segment_face(img, lm, prior, mirror_check=False), truth, box,
              "seed 8 right45: given landmarks + prior", 1),
        _tile(img, segment_face(img, lm, prior), truth, box, "mirror check (final)", 1)], 1)
    img, truth, prior = load(8, "left45")
    lm = detect_landmarks(img)
    ys, xs = np.nonzero(np.isin(truth, (3, 4)))
    box = (max(ys.min() - 30, 0), ys.max() + 30, max(xs.min() - 30, 0), xs.max() + 30)
    base = segment_face(img, lm, prior, refine=False)
    row2 = np.concatenate([
        _tile(img, base, truth, box, "seed 8 left45 lips: before", 4),
        _tile(img, align_lips(img, base), truth, box, "align_lips", 4)], 1)
    w = max(row1.shape[1], row2.shape[1])
    out = np.concatenate([np.pad(r, ((0, 0), (0, w - r.shape[1]), (0, 0))) for r in (row1, row2)], 0)
    out = cv2.resize(out, (out.shape[1] * 3 // 5, out.shape[0] * 3 // 5), interpolation=cv2.INTER_AREA)
    cv2.imwrite(str(ROOT / "docs" / "segment_mirror_lips.png"), out[..., ::-1],
                [cv2.IMWRITE_PNG_COMPRESSION, 9])
    print("wrote docs/segment_45_features.png, docs/segment_profile_prior.png, "
          "docs/segment_mirror_lips.png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
