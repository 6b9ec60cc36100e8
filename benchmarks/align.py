"""§4.1 rigid alignment over synthetic subjects: median rotation / camera-centre / translation error per view.

    .venv/bin/python benchmarks/align.py --seeds 1-12 --held-out 11,12 \\
        --data runs/bench/segment_captures runs/bench/landmark_captures --pattern 'seed{seed:04d}_512_16' \\
        --runs runs/align_bench --method joint dense

Subjects: for each seed the first ``--data`` root holding ``--pattern`` (made with
`mitsuface synth` in the first root if none does; resumable). Alignment: `pipeline.align_capture`
per method, each in its own run folder ``<runs>/align<seed>-<method>``:

* ``joint``: joint identity + pose landmark fit only (``dense=False``), the baseline;
* ``dense``: then the landmark-free region alignment (`align_rigid.refine_poses_regions`,
  ``dense=True``, the `align_capture` default);
* ``crossview``: joint fit + cross-view texture sliding (`align_rigid.refine_poses_crossview`).

Errors from `evaluate.evaluate_run`: ``rotation_error_deg`` (geodesic), ``position_error_mm``
(camera centre in the head frame, ≈ rotation error × distance) and ``translation_error_mm``
(|t − t_true|: the head origin in the camera frame), each also ``*_head_aligned``: the camera
moved into the truth head frame by `evaluate.head_gauge` (rigid map of the fitted head's face crop
onto the truth's; the two heads' frames need not coincide). Existing run folders are re-evaluated,
not re-aligned (``run_made_utc`` says when each was made). Writes benchmarks/results/align.json:
per method medians over the non-held-out seeds (``median``) and over the held-out ones
(``median_held_out``), per seed errors, seconds per capture (the whole `align_capture`,
segmentation and lighting included) and the load average (timings "under load" when > 2.5).

``--diag`` (no alignment, existing runs only) writes benchmarks/results/align_front_diag.json:
per seed and view the pose error decomposed in the camera frame (rotation vector of
R_est R_trueᵀ: x = pitch, y = yaw, z = roll, degrees; Δt = t_est − t_true, mm) for the PnP start
(``initial_pnp``), the joint landmark fit (``joint``) and the final (``dense``) pose, raw, in the
rigid head gauge (`evaluate.head_gauge`) and in a similarity gauge (the same map with the fitted
head's scale s: t ← s·t − R₂ t_g, i.e. the fitted head rescaled to the truth's size); PnP of the
photo's landmarks on the subject's true surface (the tracker's floor); the photo segmentation's
silhouette against the truth (IoU, mean outline offset at the top / bottom over the central half
of the columns and at the left / right over the rows between brows and mouth, px; false-positive
pixels by truth region: scalp, neck, background) and the same for the final render; the fitted
head's scale on the face crop; and, over seeds, correlations of the front errors with those.
"""
import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import machine, write_json  # noqa: E402

METHODS = {"joint": dict(refine="none", dense=False), "dense": dict(refine="none", dense=True),
           "crossview": dict(refine="crossview", dense=False)}
ERRORS = ("rotation_error_deg", "position_error_mm", "translation_error_mm",
          "rotation_error_deg_head_aligned", "position_error_mm_head_aligned",
          "translation_error_mm_head_aligned")
VIEWS = ("front", "left45", "right45", "left90", "right90")


def medians(per_seed: dict, seeds) -> dict:
    med = {}
    for v in VIEWS:
        rs = [per_seed[s][v] for s in seeds if s in per_seed and v in per_seed[s]]
        med[v] = {"n_aligned": len(rs), "n_seeds": len(seeds),
                  **{f"{k}_median": float(np.median([r[k] for r in rs])) if rs and all(k in r for r in rs)
                     else None for k in ERRORS}}
    return med


def _rotvec_deg(Ra, Rb) -> list:
    """Rotation vector (degrees) of Ra Rbᵀ, in the camera frame: (x pitch, y yaw, z roll)."""
    from scipy.spatial.transform import Rotation
    return np.round(Rotation.from_matrix(np.asarray(Ra) @ np.asarray(Rb).T).as_rotvec()
                    * 180 / np.pi, 3).tolist()


def _outline_offsets(mask, cols, rows) -> tuple:
    """Mean (top, bottom) row of ``mask`` over ``cols`` and mean (left, right) column over ``rows``."""
    top, bot, lef, rig = [], [], [], []
    for c in cols:
        r = np.nonzero(mask[:, c])[0]
        if len(r):
            top.append(r.min())
            bot.append(r.max())
    for r in rows:
        c = np.nonzero(mask[r])[0]
        if len(c):
            lef.append(c.min())
            rig.append(c.max())
    return tuple(float(np.mean(a)) if a else float("nan") for a in (top, bot, lef, rig))


def diag_view(run: Path, subj: Path, view: str, t, gauges: dict, truth_views: dict) -> dict:
    """Decomposed pose errors and silhouette diagnostics of one view (see the module docstring)."""
    import cv2
    from mitsuface.align_rigid import _solve_pnp
    from mitsuface.camera import Camera
    from mitsuface.detect_landmarks import template_landmark_points
    from mitsuface.evaluate import gauge_camera, load_mesh_file
    from mitsuface.segment_face import truth_to_seg
    tc = Camera.from_json(truth_views[view]["camera"])
    info = json.loads((run / "poses" / f"{view}.info.json").read_text())
    cams = {"dense": Camera.from_json((run / "poses" / f"{view}.json").read_text())}
    for k, src in (("joint", "joint_fit"), ("initial_pnp", "initial")):
        if info.get(src):
            cams[k] = Camera.from_json(info[src])
    rec = {"source": info.get("source")}
    for k, c in cams.items():
        for g, (R, tg, sc) in gauges.items():
            cc = c if R is None else gauge_camera(c, R, tg)
            # similarity gauge X_truth ≈ s R X_fit + t_g: x ∝ R₂ X_truth + (s t − R₂ t_g)
            tv = cc.t if R is None else sc * c.t - cc.R @ np.asarray(tg)
            rec[f"{k}_{g}"] = {"rot_xyz_deg": _rotvec_deg(cc.R, tc.R),
                               "rot_deg": round(float(np.linalg.norm(_rotvec_deg(cc.R, tc.R))), 3),
                               "t_xyz_mm": np.round((tv - tc.t) * 1e3, 3).tolist(),
                               "t_mm": round(float(np.linalg.norm(tv - tc.t) * 1e3), 3)}
    lj = json.loads((subj / "truth" / "labels.json").read_text())
    names = [lj[str(i)] for i in range(len(lj) - 1)]
    lab = cv2.imread(str(subj / "truth" / f"labels_{view}.png"), cv2.IMREAD_UNCHANGED)
    ref = truth_to_seg(lab, names)
    photo = cv2.imread(str(run / "segmentation" / f"{view}_photo.png"), cv2.IMREAD_UNCHANGED)
    render = cv2.imread(str(run / "segmentation" / f"{view}_render.png"), cv2.IMREAD_UNCHANGED)
    P, T, Rm = photo > 0, ref > 0, render > 0
    iou = lambda a, b: round(float((a & b).sum() / max((a | b).sum(), 1)), 4)  # noqa: E731
    rec.update(iou_face_photo_vs_truth=iou(P, T), iou_face_render_vs_truth=iou(Rm, T),
               iou_face_render_vs_photo=iou(Rm, P))
    for cls, lbl in (("nose", (2,)), ("lips", (3, 4)), ("eye_left", (8,)), ("eye_right", (9,))):
        rec[f"iou_{cls}_photo_vs_truth"] = iou(np.isin(photo, lbl), np.isin(ref, lbl))
        yt = np.nonzero(np.isin(ref, lbl))[0]
        if len(yt):   # vertical offset of the region's centroid row (px, + = lower in the image)
            for who, m in (("photo", photo), ("render", render)):
                ym = np.nonzero(np.isin(m, lbl))[0]
                rec[f"dy_{cls}_{who}_minus_truth_px"] = round(float(ym.mean() - yt.mean()), 2) if len(ym) else None
    ys, xs = np.nonzero(T)
    cx, w, h = np.median(xs), np.ptp(xs), np.ptp(ys)
    cols = range(int(cx - w / 4), int(cx + w / 4) + 1)
    rows = range(int(ys.min() + 0.35 * h), int(ys.min() + 0.75 * h))
    et, ep, er = (_outline_offsets(m, cols, rows) for m in (T, P, Rm))
    part = ("top", "bottom", "left", "right")
    rec["outline_photo_minus_truth_px"] = {k: round(a - b, 2) for k, a, b in zip(part, ep, et)}
    rec["outline_render_minus_truth_px"] = {k: round(a - b, 2) for k, a, b in zip(part, er, et)}
    inv = {int(k): v for k, v in lj.items()}
    for nm, m in (("photo_fp_px_by_truth_region", P & ~T), ("photo_fn_px_by_truth_region", T & ~P)):
        rec[nm] = {inv.get(int(k), str(k)): int((m & (lab == k)).sum()) for k in np.unique(lab[m])}
    lf = run / "landmarks" / f"{view}.json"
    if lf.is_file():
        xy = np.asarray(json.loads(lf.read_text())["xy"], float)
        vt = np.asarray(load_mesh_file(subj / "truth" / "mesh.ply").vertices, np.float64)
        idx, X = template_landmark_points(t, vt)
        ok = np.all(np.isfinite(xy[idx]), 1)
        R, tv = _solve_pnp(X[ok], xy[idx][ok], tc.K)
        rec["pnp_truth_surface"] = {"rot_xyz_deg": _rotvec_deg(R, tc.R),
                                    "t_xyz_mm": np.round((tv - tc.t) * 1e3, 3).tolist()}
    return rec


def front_diag(seeds, runs_fmt: str, subj_fmt: str) -> dict:
    """:func:`diag_view` for every view of every seed's run, the head gauges, and over-seed
    summaries (median |·| and mean of each component) and correlations for the front view."""
    from mitsuface.evaluate import CROP_RADIUS, align_rigid_landmarks, face_crop, load_mesh_file
    from mitsuface.project_photons import fitted_head
    from mitsuface.template import load_template
    t = load_template("makehuman")
    per = {}
    for s in seeds:
        run, subj = Path(runs_fmt.format(seed=s)), Path(subj_fmt.format(seed=s))
        tv = json.loads((subj / "truth" / "views.json").read_text())
        fit = np.asarray(fitted_head(run, t).vertices, np.float64)
        vt = np.asarray(load_mesh_file(subj / "truth" / "mesh.ply").vertices, np.float64)
        crop = face_crop(vt, vt[np.argmax(vt[:, 2])], CROP_RADIUS)
        R, tg = align_rigid_landmarks(fit[crop], vt[crop])          # = evaluate.head_gauge
        Rs, tgs, sc = align_rigid_landmarks(fit[crop], vt[crop], scale=True)
        gauges = {"raw": (None, None, 1.0), "head_aligned": (R, tg, 1.0),
                  "similarity": (Rs, tgs, sc)}
        per[s] = {"head_gauge_rot_xyz_deg": _rotvec_deg(R, np.eye(3)),
                  "head_gauge_t_xyz_mm": np.round(tg * 1e3, 3).tolist(),
                  "fit_scale_face_crop": round(float(sc), 5),
                  "views": {v: diag_view(run, subj, v, t, gauges, tv) for v in VIEWS
                            if (run / "poses" / f"{v}.json").is_file()}}
        print("diag", s, json.dumps({k: per[s]["views"]["front"].get(k) for k in
                                     ("dense_raw", "dense_head_aligned", "dense_similarity")}), flush=True)
    summ = {}
    for v in VIEWS:
        rs = [per[s]["views"][v] for s in seeds if v in per[s]["views"]]
        sv = {"n": len(rs)}
        for k in rs[0]:
            if isinstance(rs[0][k], dict) and "rot_xyz_deg" in rs[0][k] and all(k in r for r in rs):
                a = np.array([r[k]["rot_xyz_deg"] for r in rs])
                b = np.array([r[k]["t_xyz_mm"] for r in rs])
                sv[k] = {"rot_xyz_deg_median_abs": np.round(np.median(np.abs(a), 0), 3).tolist(),
                         "rot_xyz_deg_mean": np.round(a.mean(0), 3).tolist(),
                         "t_xyz_mm_median_abs": np.round(np.median(np.abs(b), 0), 3).tolist(),
                         "t_xyz_mm_mean": np.round(b.mean(0), 3).tolist()}
                if "t_mm" in rs[0][k]:
                    sv[k]["rot_deg_median"] = round(float(np.median([r[k]["rot_deg"] for r in rs])), 3)
                    sv[k]["t_mm_median"] = round(float(np.median([r[k]["t_mm"] for r in rs])), 3)
        for k in ("outline_photo_minus_truth_px", "outline_render_minus_truth_px"):
            sv[k + "_mean"] = {q: round(float(np.nanmean([r[k][q] for r in rs])), 2) for q in rs[0][k]}
        sv["iou_face_photo_vs_truth_median"] = float(np.median([r["iou_face_photo_vs_truth"] for r in rs]))
        summ[v] = sv
    f = [per[s]["views"]["front"] for s in seeds]
    targets = {f"{g}_{c}": np.array([r[f"dense_{g}"][q][i] for r in f])
               for g in ("raw", "head_aligned") for c, q, i in
               (("pitch", "rot_xyz_deg", 0), ("ty", "t_xyz_mm", 1), ("tz", "t_xyz_mm", 2))}
    targets["dense_minus_joint_pitch"] = np.array([r["dense_raw"]["rot_xyz_deg"][0]
                                                   - r["joint_raw"]["rot_xyz_deg"][0] for r in f])
    feats = {"outline_top_px": [r["outline_photo_minus_truth_px"]["top"] for r in f],
             "outline_bottom_px": [r["outline_photo_minus_truth_px"]["bottom"] for r in f],
             "render_top_px": [r["outline_render_minus_truth_px"]["top"] for r in f],
             "render_bottom_px": [r["outline_render_minus_truth_px"]["bottom"] for r in f],
             "iou_face": [r["iou_face_photo_vs_truth"] for r in f],
             "dy_nose_photo_px": [r["dy_nose_photo_minus_truth_px"] for r in f],
             "dy_lips_photo_px": [r["dy_lips_photo_minus_truth_px"] for r in f],
             "fp_scalp_px": [r["photo_fp_px_by_truth_region"].get("scalp", 0) for r in f],
             "fp_neck_px": [r["photo_fp_px_by_truth_region"].get("neck", 0) for r in f],
             "fit_scale": [per[s]["fit_scale_face_crop"] for s in seeds],
             "joint_pitch_deg": [r["joint_raw"]["rot_xyz_deg"][0] for r in f],
             "pnp_truth_surface_pitch_deg": [r["pnp_truth_surface"]["rot_xyz_deg"][0] for r in f],
             "head_aligned_pitch_deg": list(targets["head_aligned_pitch"])}
    corr = {fk: {tk: round(float(np.corrcoef(fv, tv)[0, 1]), 3) for tk, tv in targets.items()}
            for fk, fv in feats.items()}
    # the front camera distance z₀ ≈ 0.61 m: a head fitted s⁻¹ times too large sits s⁻¹ times as far
    z0 = np.array([json.loads(json.loads(Path(subj_fmt.format(seed=s), "truth", "views.json")
                                         .read_text())["front"]["camera"])["t"][2] for s in seeds])
    pred = (1.0 / np.array(feats["fit_scale"]) - 1.0) * z0 * 1e3
    slope = float(np.polyfit(targets["head_aligned_pitch"], targets["head_aligned_ty"], 1)[0])
    return {"seeds": list(seeds), "runs": runs_fmt, "subjects": subj_fmt, "per_seed": per,
            "summary": summ, "front_correlations": corr,
            "front_scale_depth": {"tz_head_aligned_predicted_mm": np.round(pred, 3).tolist(),
                                  "corr_with_tz_head_aligned": round(float(np.corrcoef(
                                      pred, targets["head_aligned_tz"])[0, 1]), 3)},
            "front_pitch_ty_coupling": {"slope_mm_per_deg": round(slope, 3),
                                        "lever_arm_mm": round(slope / np.radians(1.0), 1),
                                        "corr": corr["head_aligned_pitch_deg"]["head_aligned_ty"]}}


#: Dense-stage trials of ``--trial``: module constants of mitsuface.align_rigid set for the run.
TRIALS = {
    "baseline": {},
    "label_edge_0.3_all_views": {"FACE_LABEL_EDGE_WEIGHT": 0.3, "FACE_LABEL_EDGE_MAX_YAW_DEG": 180.0},
    "label_edge_0_all_views": {"FACE_LABEL_EDGE_WEIGHT": 0.0, "FACE_LABEL_EDGE_MAX_YAW_DEG": 180.0},
    "label_edge_0.3_front": {"FACE_LABEL_EDGE_WEIGHT": 0.3, "FACE_LABEL_EDGE_MAX_YAW_DEG": 25.0},
    "nose_weight_0": {"DENSE_REGION_WEIGHTS": {"nose": 0.0}},
}


def dense_trial(run: Path, subj: Path, settings: dict) -> dict:
    """Re-run only the dense stage of an existing ``align_capture`` run (`pipeline._align_dense`
    from the run's stored joint-fit poses, joint identity and landmarks; then the profile views
    without landmarks from the front pose turned by ±90°, as ``align_capture`` does) with the
    align_rigid constants ``settings``, and its errors against the truth (raw and head-aligned;
    rotation vector of R Rᵀ_true in the camera frame, degrees; Δt mm). Nothing is written to
    ``run``. The current segment_face code is used, so compare with the ``baseline`` trial, not
    with the stored run."""
    import copy
    import tempfile
    from scipy.spatial.transform import Rotation
    from mitsuface import align_rigid as ar
    from mitsuface.camera import Camera
    from mitsuface.detect_landmarks import load_rgb8
    from mitsuface.evaluate import gauge_camera, head_gauge
    from mitsuface.pipeline import _PROFILE_YAW, _align_dense, _dense_targets, _segment_module
    from mitsuface.template import load_template
    from mitsuface.types import Landmarks
    saved = {k: copy.deepcopy(getattr(ar, k)) for k in settings}
    try:
        for k, v in settings.items():
            setattr(ar, k, copy.deepcopy(v))
        t, seg = load_template("makehuman"), _segment_module()
        w0 = np.asarray(json.loads((run / "identity.json").read_text())["joint_identity"], np.float32)
        views, prof = {}, []
        for pf in sorted((run / "poses").glob("*.info.json")):
            v = pf.name.split(".")[0]
            info = json.loads(pf.read_text())
            photo = load_rgb8(subj / "capture" / f"{v}.jpg")
            lf = run / "landmarks" / f"{v}.json"
            if info.get("joint_fit") and lf.is_file():
                d = json.loads(lf.read_text())
                lm = Landmarks(np.asarray(d["xy"], float), np.asarray(d["z"], float), d["width"], d["height"])
                views[v] = (photo, lm, Camera.from_json(info["joint_fit"]))
            else:
                prof.append((v, photo))
        t0 = time.time()
        w, cams, info = _align_dense(seg, t, w0, views, ar.DENSE_ROUNDS)
        mesh = t.mesh.with_vertices(t.shape(identity=w).astype(np.float32))
        for v, photo in prof:
            prior = ar.yawed_camera(cams["front"], _PROFILE_YAW[v])
            tg = _dense_targets(seg, t, mesh, photo, None, prior, ("face", "lips", "eye_left", "eye_right"))
            if "face" in tg:
                _, (prior,), _ = ar.refine_poses_regions([(tg, prior)], t, w, n_identity=0)
            cams[v] = prior
        secs = time.time() - t0
    finally:
        for k, v in saved.items():
            setattr(ar, k, v)
    with tempfile.TemporaryDirectory() as tmp:
        (Path(tmp) / "identity.json").write_text(json.dumps({"identity": w.astype(float).tolist()}))
        g = head_gauge(Path(tmp), subj / "truth")
    truth = json.loads((subj / "truth" / "views.json").read_text())
    out = {}
    for v, c in cams.items():
        tc = Camera.from_json(truth[v]["camera"])
        ga = gauge_camera(c, g["R"], g["t"])
        out[v] = {"rotation_error_deg": round(ar.rotation_angle_deg(c.R, tc.R), 4),
                  "translation_error_mm": round(float(np.linalg.norm(c.t - tc.t) * 1e3), 3),
                  "rotation_error_deg_head_aligned": round(ar.rotation_angle_deg(ga.R, tc.R), 4),
                  "translation_error_mm_head_aligned": round(float(np.linalg.norm(ga.t - tc.t) * 1e3), 3),
                  "rot_xyz_deg": np.round(Rotation.from_matrix(c.R @ tc.R.T).as_rotvec() * 180 / np.pi, 3).tolist(),
                  "t_xyz_mm": np.round((c.t - tc.t) * 1e3, 3).tolist(),
                  "t_xyz_mm_head_aligned": np.round((ga.t - tc.t) * 1e3, 3).tolist()}
    return {"views": out, "seconds_dense": round(secs, 1), "loadavg_1min": os.getloadavg()[0],
            "dense_cost": info["cost"]}


def trial_medians(trials: dict) -> dict:
    """Per trial: its seeds and, per view, the medians over those seeds of the trial and of the
    ``baseline`` trial on the same seeds (paired; a trial's seeds need a baseline run)."""
    keys = ("rotation_error_deg", "translation_error_mm", "rotation_error_deg_head_aligned",
            "translation_error_mm_head_aligned")
    base, out = trials.get("baseline", {}), {}
    for name, per in trials.items():
        seeds = sorted((s for s in per if s in base), key=int)
        med = lambda src, v, k: float(np.median([src[s]["views"][v][k] for s in seeds]))  # noqa: E731
        out[name] = {"seeds": seeds, **{
            v: {**{k: med(per, v, k) for k in keys}, **{f"baseline_{k}": med(base, v, k) for k in keys}}
            for v in VIEWS if seeds and all(v in per[s]["views"] and v in base[s]["views"] for s in seeds)}}
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", default="1-10")
    ap.add_argument("--held-out", default="", help="seeds reported apart (not used for choices)")
    ap.add_argument("--data", nargs="+", default=["runs/bench-align"])
    ap.add_argument("--pattern", default="seed{seed:04d}")
    ap.add_argument("--runs", default=None, help="folder of the align runs (default: first --data)")
    ap.add_argument("--size", type=int, default=512)
    ap.add_argument("--spp", type=int, default=32)
    ap.add_argument("--method", nargs="+", choices=tuple(METHODS), default=["joint", "dense"])
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "align.json"))
    ap.add_argument("--diag", action="store_true",
                    help="decompose the errors of existing runs (no alignment); writes --out "
                         "(default benchmarks/results/align_front_diag.json)")
    ap.add_argument("--trial", nargs="+", choices=tuple(TRIALS), default=None,
                    help="with --diag: re-run the dense stage of the runs with these settings "
                         "(dense_trial) on --trial-seeds; results kept in --out and reused")
    ap.add_argument("--trial-seeds", default="4,5,7")
    a = ap.parse_args()
    if a.diag:
        from mitsuface.cli import _parse_seeds
        runs = a.runs or a.data[0]
        out = a.out if "--out" in sys.argv else str(Path(__file__).parent / "results" / "align_front_diag.json")
        res = front_diag(_parse_seeds(a.seeds), str(Path(runs) / f"align{{seed:04d}}-{a.method[-1]}"),
                         str(Path(a.data[0]) / a.pattern))
        old = json.loads(Path(out).read_text()).get("dense_trials", {}) if Path(out).is_file() else {}
        trials = {k: dict(v) for k, v in old.items() if k != "medians"}
        for name in a.trial or []:
            for s in _parse_seeds(a.trial_seeds):
                if str(s) in trials.get(name, {}):
                    continue
                r = dense_trial(Path(runs) / f"align{s:04d}-{a.method[-1]}",
                                Path(a.data[0]) / a.pattern.format(seed=s), TRIALS[name])
                trials.setdefault(name, {})[str(s)] = r
                print("trial", name, s, {v: (x["rotation_error_deg"], x["translation_error_mm"])
                                         for v, x in r["views"].items()}, flush=True)
        if trials:
            trials["medians"] = trial_medians(trials)
        la = os.getloadavg()[0]
        write_json(out, {"machine": machine(), "loadavg_1min": la, "under_load": bool(la > 2.5),
                         "timings_note": "seconds_dense of the trials measured under load "
                                         "(2 shared cores; loadavg_1min per trial)", **res,
                         "dense_trials": trials, "dense_trial_settings": TRIALS})
        return
    from mitsuface.cli import _parse_seeds
    from mitsuface.evaluate import evaluate_run
    from mitsuface.pipeline import align_capture
    from mitsuface.synth import synthesize
    seeds = _parse_seeds(a.seeds)
    held = set(_parse_seeds(a.held_out)) if a.held_out else set()
    roots = [Path(d) for d in a.data]
    runs = Path(a.runs) if a.runs else roots[0]
    per_method, loads = {}, []
    for method in a.method:
        per_seed, times, sources, made = {}, [], {}, {}
        for seed in seeds:
            name = a.pattern.format(seed=seed)
            subj = next((r / name for r in roots if (r / name / "truth" / "subject.json").is_file()),
                        roots[0] / name)
            if not (subj / "truth" / "subject.json").is_file():
                synthesize(seed, subj, size=a.size, spp=a.spp, progress=False)
            sources[seed] = str(subj)
            run = runs / f"align{seed:04d}-{method}"
            if not (run / "summary.json").is_file():
                align_capture(subj, run, progress=False, **METHODS[method])
                loads.append(os.getloadavg()[0])
            # align_capture's own wall time (also for runs made by an earlier invocation)
            times.append(json.loads((run / "summary.json").read_text())["seconds"])
            ev = evaluate_run(run, subj / "truth")
            per_seed[seed] = {v: {k: r[k] for k in ERRORS if k in r} for v, r in ev["views"].items()}
            made[seed] = time.strftime("%Y-%m-%d %H:%M", time.gmtime((run / "summary.json").stat().st_mtime))
            print(method, seed, per_seed[seed], flush=True)
        tune = [s for s in seeds if s not in held]
        per_method[method] = {"median": medians(per_seed, tune),
                              "median_held_out": medians(per_seed, sorted(held)) if held else None,
                              "per_seed": per_seed, "subjects": sources,
                              "run_made_utc": made,
                              "seconds_per_capture_median": float(np.median(times)) if times else None}
        print(method, per_method[method]["median"], flush=True)
    # load average after each new run (the current one when every run was already there)
    la = float(np.median(loads)) if loads else os.getloadavg()[0]
    write_json(a.out, {"machine": machine(), "size": a.size, "spp": a.spp, "seeds": seeds,
                       "held_out": sorted(held), "loadavg_1min_median": la,
                       "under_load": bool(la > 2.5), "methods": per_method})


if __name__ == "__main__":
    main()
