"""How a profile's photo segmentation changes when it is made again at the refinement's camera.

For every view without landmarks of a finished `mitsuface refine` run (the profiles the landmarker
missed: their Seg(I^R) comes from the prior path of ``segment_face``, seeded by a render at the
alignment's pose) this measures, against the truth label map of the synthetic subject:

* ``turn_deg``: how far the camera has turned, relative to the front camera, between the pose the
  alignment segmented the photo at and the refinement's bundle (``bundle/poses``; the cameras of
  ``prepare_0``) — :func:`mitsuface.refine_run.resegment_turn`, what ``[run] resegment_deg``
  compares;
* ``silhouette_iou`` / ``mean_class_iou`` of the alignment's Seg(I^R) (``"align"``) and of the
  one :func:`mitsuface.refine_run.resegment_photo` makes from the start mesh v⁰ at that camera
  (``"again"``), which is what ``prepare_0`` makes when the turn exceeds ``resegment_deg``;
* the mean IoU of the segmentation flow (after the warp, the refinement's size) the refinement's
  ``prepare_0`` recorded for the view.

The truth folder is ``runs/bench/refine_captures/<run name>_<--size>/truth``. Writes JSON.

    .venv/bin/python benchmarks/resegment_diag.py runs/bench/refine/s24rb1/full/seed0100 ... \\
        --out benchmarks/results/resegment_diag_s30.json
"""
from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import runs_cli  # noqa: E402  (benchmarks/common.py)

SIZE = 1024


def _scores(seg: np.ndarray, truth: np.ndarray) -> dict:
    from mitsuface.project_photons import class_iou
    a, b = seg > 0, truth > 0
    return {"silhouette_iou": round(float((a & b).sum() / max((a | b).sum(), 1)), 4),
            "mean_class_iou": round(float(np.mean(list(class_iou(seg, truth).values()) or [0])), 4)}


def diagnose(run: Path) -> dict:
    import cv2
    from mitsuface.camera import Camera
    from mitsuface.refine_run import _load_photos, resegment_photo, resegment_turn
    from mitsuface.segment_face import truth_to_seg
    from mitsuface.template import load_template
    st = json.loads((run / "stages.json").read_text())
    truth_dir = ROOT / "runs" / "bench" / "refine_captures" / f"{run.name}_{SIZE}" / "truth"
    t = load_template(st["config"]["template"])
    views = st["config"]["views"]
    front = st["config"]["front"]
    photos = _load_photos(run / "align", Path(st["capture"]), views)
    mesh0 = t.mesh.with_vertices(np.load(run / "start" / "vertices.npy"))
    cams = {v: Camera.from_json((run / "bundle" / "poses" / f"{v}.json").read_text()) for v in photos}
    prep = json.loads((run / "prepare_0" / "prepare.json").read_text())
    out = {"run": str(run), "views": {}}
    for v, p in photos.items():
        if v == front or p.landmarks is not None:
            continue
        truth = truth_to_seg(cv2.imread(str(truth_dir / f"labels_{v}.png"), cv2.IMREAD_UNCHANGED),
                             t.region_names)
        t0 = time.perf_counter()
        again = resegment_photo(t, mesh0, p, cams[v], cams[front])
        out["views"][v] = {
            "turn_deg": round(resegment_turn(p, cams[v], cams[front]), 3),
            "align": _scores(p.seg, truth), "again": _scores(again.seg, truth),
            "again_seconds": round(time.perf_counter() - t0, 2),
            "prepare_0_flow_mean_iou_after": prep["info"].get(v, {}).get("mean_iou_after"),
            "prepare_0_resegmented": v in prep.get("resegmented", {})}
        print(run.name, v, out["views"][v], file=sys.stderr, flush=True)
    return out


def main():
    runs_cli(__doc__, "resegment_diag", diagnose, truth_size=SIZE)


if __name__ == "__main__":
    main()
