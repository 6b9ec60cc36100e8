"""Where L_sem's occluding-contour samples are sent, on finished `mitsuface refine` runs.

For every outer iteration k and view of a run this rebuilds L_sem's sample pixels exactly as the
refinement did (``refine_geometry.sem_mask`` on v^k = the start or ``refine_{k-1}`` mesh, the
prepared camera at the refine size, ``prepare_k/<view>_seg_render.png``) and compares the flow
they were pulled by with the photo's silhouette (``align/segmentation/<view>_photo.png`` at the
refine size):

* ``photo_contour_px``: |s_P(x)|, how far the photo silhouette is from the sample (px);
* ``target_sd_px``: |s_P(x + f(x))|, how far from the photo silhouette the target lands;
* ``excess``: samples moved ≥ 3 px further than the photo silhouette is from them
  (|f| − |s_P(x)| ≥ 3), their count and share of Σ‖f‖² (L_sem's sum at the start);
* ``jaw_profile``: the samples on the truth's jaw/profile evaluation region (template topology),
  their median label-flow component along the render silhouette's outward normal
  (``refine_geometry.contour_normal``);

for the label flow the run used (``prepare_k/<view>_flow.npy``, or what its [run] sem_flow made of
it) and for ``contour_distance_flow`` on the same samples. s_P: signed distance to the photo
silhouette (px, outside positive). Writes JSON (``--out``).

    .venv/bin/python benchmarks/sem_contour_flow_diag.py runs/bench/refine/s19_full_88/full/seed0088 ... \
        --out benchmarks/results/sem_contour_flow_diag.json
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import runs_cli  # noqa: E402  (benchmarks/common.py)

EXCESS_PX = 3.0


def _sd(fg: np.ndarray) -> np.ndarray:
    from mitsuface.refine_geometry import _signed_distance
    return _signed_distance(fg, 0.0)


def _stats(flow, ys, xs, dp) -> dict:
    f = flow[ys, xs].astype(np.float64)
    fm = np.linalg.norm(f, axis=1)
    h, w = dp.shape
    tx = np.clip(np.round(xs + f[:, 0]).astype(int), 0, w - 1)
    ty = np.clip(np.round(ys + f[:, 1]).astype(int), 0, h - 1)
    here = np.abs(dp[ys, xs])
    land = np.abs(dp[ty, tx])
    exc = fm - here >= EXCESS_PX
    sq = fm ** 2
    return {"flow_px_median": round(float(np.median(fm)), 3),
            "flow_px_p90": round(float(np.percentile(fm, 90)), 3),
            "target_sd_px_median": round(float(np.median(land)), 3),
            "target_sd_px_p90": round(float(np.percentile(land, 90)), 3),
            "excess_samples": int(exc.sum()),
            "excess_share_of_sum_f2": round(float(sq[exc].sum() / max(sq.sum(), 1e-12)), 3)}


def diagnose(run: Path) -> dict:
    import cv2
    from mitsuface.camera import Camera
    from mitsuface.evaluate import REGION_NAMES, evaluation_regions, load_mesh_file
    from mitsuface.render import raycast
    from mitsuface.refine_geometry import (contour_distance_flow, contour_normal, contour_normal_flow,
                                           sem_mask)
    from mitsuface.refine_run import scale_camera
    from mitsuface.template import load_template
    st = json.loads((run / "stages.json").read_text())
    cfg = st["config"]
    t = load_template(cfg.get("template", "makehuman"))
    out = {"run": str(run), "sem_flow": cfg.get("sem_flow", "full"), "outer": {}}
    truth = Path(st["capture"]) / "truth"
    jaw_faces = None
    if (truth / "vertex_regions.npy").is_file() and (truth / "mesh.ply").is_file():
        tm = load_mesh_file(truth / "mesh.ply")
        reg = evaluation_regions(np.load(truth / "vertex_regions.npy"), REGION_NAMES, tm.vertices,
                                 tm.vertices[np.argmax(tm.vertices[:, 2])])
        jaw_faces = reg["jaw_profile"][t.mesh.faces].any(axis=1)
    for k in range(int(cfg["outer"])):
        prep = run / f"prepare_{k}"
        mesh_file = run / ("start/mesh.ply" if k == 0 else f"refine_{k - 1}/mesh.ply")
        if not prep.is_dir() or not mesh_file.is_file():
            break
        mesh = load_mesh_file(mesh_file)
        rec = {}
        for v in cfg["views"]:
            ff = prep / f"{v}_flow.npy"
            if not ff.is_file():
                continue
            cam = scale_camera(Camera.from_json((prep / f"{v}_camera.json").read_text()), cfg["size"])
            seg_photo = cv2.imread(str(run / "align" / "segmentation" / f"{v}_photo.png"), cv2.IMREAD_UNCHANGED)
            seg = cv2.resize(seg_photo, (cam.width, cam.height), interpolation=cv2.INTER_NEAREST)
            seg_k = cv2.imread(str(prep / f"{v}_seg_render.png"), cv2.IMREAD_UNCHANGED)
            m = sem_mask(t, mesh, cam, seg_k, cfg["sem_band_px"], cfg["sem_exclude"], cfg["sem_edges"])
            ys, xs = np.nonzero(m)
            if not len(ys):
                continue
            dp = _sd(seg > 0)
            flow = np.load(ff)
            used = flow
            if out["sem_flow"] == "normal":
                used = contour_normal_flow(flow, seg_k)
            elif out["sem_flow"] == "distance":
                used = contour_distance_flow(seg, seg_k)
            jaw = {}
            if jaw_faces is not None:
                fid = raycast(mesh, cam)["face_id"][ys, xs]
                on = (fid >= 0) & jaw_faces[np.maximum(fid, 0)]
                if on.any():
                    fn = np.sum(flow[ys[on], xs[on]] * contour_normal(seg_k)[ys[on], xs[on]], axis=1)
                    jaw = {"samples": int(on.sum()),
                           "label_flow_normal_px_median": round(float(np.median(fn)), 3),
                           "photo_contour_px_median": round(float(np.median(np.abs(dp[ys[on], xs[on]]))), 3)}
            rec[v] = {"samples": int(len(ys)), "jaw_profile": jaw,
                      "photo_contour_px_median": round(float(np.median(np.abs(dp[ys, xs]))), 3),
                      "label_flow": _stats(flow, ys, xs, dp),
                      "run_flow": _stats(used, ys, xs, dp),
                      "distance_flow": _stats(contour_distance_flow(seg, seg_k), ys, xs, dp)}
        out["outer"][str(k)] = rec
    return out


def main():
    res = runs_cli(__doc__, "sem_contour_flow_diag", diagnose, excess_px=EXCESS_PX)
    for r in res["runs"]:
        for k, rec in r["outer"].items():
            for v, s in rec.items():
                print(f"{r['run']} k={k} {v}: J={s['samples']} excess label {s['label_flow']['excess_samples']} "
                      f"({s['label_flow']['excess_share_of_sum_f2']:.0%}) distance "
                      f"{s['distance_flow']['excess_samples']}; target |s_P| label "
                      f"{s['label_flow']['target_sd_px_median']} distance {s['distance_flow']['target_sd_px_median']}")


if __name__ == "__main__":
    main()
