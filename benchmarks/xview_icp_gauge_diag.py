"""Diagnosis: gauge the bundled cameras onto the fitted head by ICP of the bundle's own structure.

    .venv/bin/python benchmarks/xview_icp_gauge_diag.py --seeds 87-97 \\
        --out benchmarks/results/xview_icp_gauge_diag_s21.json

The alignment's bundle (pipeline.bundle_aligned) fixes the cameras' relative poses and then turns
the set back onto the landmark cameras' mean orientation ("robust" re-gauge), so the three share
that mean's error against the head (~1°, session 20: it drives the face turn that leaves the ears
behind in the refinement). The bundle also triangulates a structure: thousands of surface points
seen by two or three photos. Fitting the fitted head onto that structure by rigid point-to-plane
ICP (evaluate.icp, closest points, 10 % trimmed) is, without any truth, the same thing the
evaluation's gauge does with the truth surface (the fitted head's least-squares place on the real
face): this script measures how close that gets the cameras.

For each subject (1024-px capture and its alignment ``runs/bench/align1024/seed{S}``): one more
bundle round from the alignment's final cameras at the alignment's settings (cross-view flow at
1024 px on the fitted head), the robust re-gauge onto those cameras (what ``align`` does), then
the structure moved into that frame and the ICP map applied to every camera. Errors against the
truth cameras relative to the fitted head (evaluate.pose_record ``*_head_aligned``), for: the
alignment's cameras, the extra round, the ICP gauge; and as a floor, the truth cameras carried by
the difference between the ICP-to-truth-surface gauge and the evaluation's (Umeyama) gauge.
Reads truth for the comparison only.
"""
import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

VIEWS = ("front", "left45", "right45")


def icp_gauge(cams: dict, mesh, Y: np.ndarray) -> tuple:
    """:func:`mitsuface.xview_bundle.icp_regauge` of ``cams`` with the structure Y (P, 3) seen by
    them, plus the trimmed (best 90 %) RMS distance of the moved structure to ``mesh``.
    Returns (cams, rotation deg, shift mm, RMS mm)."""
    from mitsuface.evaluate import SurfaceIndex
    from mitsuface.xview_bundle import icp_regauge, structure_moved
    out, info = icp_regauge(cams, mesh, Y)
    d = SurfaceIndex(mesh.vertices.astype(np.float64), mesh.faces).closest(structure_moved(cams, out, Y, 1.0))[1]
    return out, info["rotation_deg"], info["shift_mm"], float(np.sqrt(np.mean(np.sort(d)[:int(len(d) * 0.9)] ** 2)) * 1e3)


def truth_icp_gauge(mesh, truth_dir: Path, gauge: dict) -> dict:
    """The ICP gauge of the fitted head ``mesh`` onto the truth face crop (``truth_dir/mesh.ply``),
    started from the evaluation's ``gauge`` (evaluate.head_gauge): {"R", "t"}, X_truth ≈ R X + t."""
    from mitsuface.evaluate import face_crop, icp, load_mesh_file
    tv = np.asarray(load_mesh_file(truth_dir / "mesh.ply").vertices, np.float64)
    crop = face_crop(tv, tv[np.argmax(tv[:, 2])])
    R, t = icp(mesh.vertices.astype(np.float64), mesh.faces, tv[crop], gauge["R"], gauge["t"], iters=50)
    return {"R": R, "t": t}


def errors(cams: dict, truth: dict, gauge, gauge_icp=None) -> dict:
    """Head-aligned errors per view under the evaluation's gauge and, with ``gauge_icp``, under
    the ICP gauge of the fitted head onto the truth face crop (keys suffixed ``_icp_gauge``)."""
    from mitsuface.evaluate import pose_record
    out = {}
    for v, c in cams.items():
        r = pose_record(c, truth[v], gauge)
        out[v] = {k.replace("_head_aligned", ""): r[k] for k in r if k.endswith("_head_aligned")}
        if gauge_icp is not None:
            r = pose_record(c, truth[v], gauge_icp)
            out[v].update({k.replace("_head_aligned", "_icp_gauge"): r[k] for k in r
                           if k.endswith("_head_aligned")})
    return out


def crop_uniform(mesh, Y: np.ndarray, radius: float, voxel: float) -> np.ndarray:
    """The points of Y (P, 3) within ``radius`` m of the mesh's nose tip (its most +z vertex),
    one per ``voxel`` m cell (the first of each), so that the fit weighs the face crop by area,
    as the evaluation's gauge does, not by how many photo pixels saw it."""
    tip = mesh.vertices[np.argmax(mesh.vertices[:, 2])].astype(np.float64)
    Y = Y[np.linalg.norm(Y - tip, axis=1) <= radius]
    _, first = np.unique(np.floor(Y / voxel).astype(np.int64), axis=0, return_index=True)
    return Y[np.sort(first)]


def bundle_round(mesh, cams0: dict, photos, cfg) -> tuple:
    """One bundle round from ``cams0`` (full size): cross-view pairs, bundle adjustment with
    the structure, robust re-gauge onto cams0. Returns (re-gauged small cams, structure Y in
    their frame, bundle info, re-gauge info, reprojection check px, small cams0)."""
    from mitsuface.project_photons import _interp
    from mitsuface.refine_run import _flow_views, _xview_pairs
    from mitsuface.xview_bundle import SIGMA_PX, bundle_adjust, regauge, structure_moved
    small, bcfg = _flow_views(VIEWS, cams0, photos, cfg, cfg.xview_bundle_size)
    prs, _ = _xview_pairs(mesh, list(VIEWS), small, bcfg, False, 0)
    scams = {v: c for v, (_, c, _) in small.items()}
    badj, binfo, X = bundle_adjust(scams, prs, mesh, sigma_px=SIGMA_PX * bcfg.size / cfg.size,
                                   return_points=True)
    Xs = np.concatenate([_interp(mesh.vertices.astype(np.float64), mesh, p.samples.face, p.samples.bary)
                         for p in prs if len(p.samples.face)])[::4]
    rg_cams, rg = regauge(badj, scams, Xs, robust=True)
    Y = structure_moved(badj, rg_cams, X, rg["scale"])
    chk = max(float(np.max(np.abs(rg_cams[v].project(Y) - badj[v].project(X)))) for v in VIEWS)
    return rg_cams, Y, binfo, rg, chk


def one(seed: int, cap: Path, al: Path) -> dict:
    from mitsuface.camera import Camera
    from mitsuface.evaluate import gauge_camera, head_gauge
    from mitsuface.pipeline import ALIGN_BUNDLE
    from mitsuface.project_photons import fitted_head
    from mitsuface.evaluate import CROP_RADIUS
    from mitsuface.refine_run import RefineConfig, _load_photos
    from mitsuface.template import load_template
    t0 = time.perf_counter()
    t = load_template("makehuman")
    vj = json.loads((cap / "truth" / "views.json").read_text())
    truth = {v: Camera.from_json(vj[v]["camera"]) for v in VIEWS}
    gauge = head_gauge(al, cap / "truth")
    cams0 = {v: Camera.from_json((al / "poses" / f"{v}.json").read_text()) for v in VIEWS}
    mesh = fitted_head(al, t)
    cfg = replace(RefineConfig(), views=list(VIEWS), front="front", **ALIGN_BUNDLE)
    photos = _load_photos(al, cap / "capture", VIEWS)
    full = lambda cs: {v: Camera(cams0[v].K, cams0[v].width, cams0[v].height, cs[v].R, cs[v].t)  # noqa: E731
                       for v in VIEWS}
    # the ICP gauge of the fitted head onto the truth surface (face crop), and a floor: the truth
    # cameras for the fitted head placed so, measured in the evaluation's (Umeyama) gauge
    gicp = truth_icp_gauge(mesh, cap / "truth", gauge)
    Rg, tg = gicp["R"], gicp["t"]
    ideal = {v: gauge_camera(truth[v], Rg.T, -Rg.T @ tg) for v in VIEWS}
    dRg = float(np.degrees(np.arccos(np.clip((np.trace(Rg @ gauge["R"].T) - 1) / 2, -1, 1))))
    rg_cams, Y, binfo, rg, chk = bundle_round(mesh, cams0, photos, cfg)
    icp_cams, ang, sh, rms = icp_gauge(rg_cams, mesh, Y)
    Yc = crop_uniform(mesh, Y, CROP_RADIUS, 0.003)
    crop_cams, ang_c, sh_c, rms_c = icp_gauge(rg_cams, mesh, Yc)
    # a second round from the ICP-gauged cameras: flow, bundle, re-gauge onto them, ICP again
    rg2, Y2, binfo2, rg2i, _ = bundle_round(mesh, full(crop_cams), photos, cfg)
    icp2_cams, ang2, sh2, rms2 = icp_gauge(rg2, mesh, crop_uniform(mesh, Y2, CROP_RADIUS, 0.003))
    E = lambda cs: errors(cs, truth, gauge, gicp)  # noqa: E731
    return {"aligned": E(cams0), "extra_round": E(full(rg_cams)), "icp": E(full(icp_cams)),
            "icp_crop": E(full(crop_cams)), "icp_crop_2rounds": E(full(icp2_cams)),
            "icp_floor": E(ideal),
            "icp_map": {"rotation_deg": round(ang, 4), "shift_mm": round(sh, 3), "trimmed_rms_mm": round(rms, 3)},
            "icp_crop_map": {"rotation_deg": round(ang_c, 4), "shift_mm": round(sh_c, 3),
                             "trimmed_rms_mm": round(rms_c, 3), "points": int(len(Yc))},
            "icp_crop_2rounds_map": {"rotation_deg": round(ang2, 4), "shift_mm": round(sh2, 3),
                                     "trimmed_rms_mm": round(rms2, 3)},
            "icp_vs_umeyama_truth_deg": round(dRg, 4),
            "structure_points": int(len(Y)), "reprojection_check_px": round(chk, 6),
            "bundle": {k: binfo[k] for k in ("points", "reprojection_median_px", "point_to_mesh_median_mm")},
            "regauge": rg, "seconds": round(time.perf_counter() - t0, 1),
            "cameras": {k: {v: json.loads(c.to_json()) for v, c in cs.items()} for k, cs in
                        (("icp_crop", full(crop_cams)), ("icp_crop_2rounds", full(icp2_cams)))}}


def medians(per: dict) -> dict:
    out = {}
    for key in ("aligned", "extra_round", "icp", "icp_crop", "icp_crop_2rounds", "icp_floor"):
        out[key] = {v: {m + g: float(np.median([per[s][key][v][m + g] for s in per]))
                        for m in ("rotation_error_deg", "translation_error_mm", "position_error_mm")
                        for g in ("", "_icp_gauge")}
                    for v in VIEWS}
    return out


def main():
    from mitsuface.cli import _parse_seeds
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", default="87-97")
    ap.add_argument("--capture", default="runs/bench/refine_captures/seed{seed:04d}_1024")
    ap.add_argument("--align", default="runs/bench/align1024/seed{seed:04d}")
    ap.add_argument("--out", required=True)
    a = ap.parse_args()
    out = Path(a.out)
    res = json.loads(out.read_text()) if out.is_file() else {"per_seed": {}}
    for seed in _parse_seeds(a.seeds):
        r = one(seed, REPO / a.capture.format(seed=seed), REPO / a.align.format(seed=seed))
        res["per_seed"][str(seed)] = r
        print(seed, {k: [round(r[k][v]["rotation_error_deg" + g], 2) for v in VIEWS for g in ("", "_icp_gauge")]
                     for k in ("aligned", "extra_round", "icp", "icp_crop", "icp_crop_2rounds", "icp_floor")},
              r["icp_crop_map"], flush=True)
        res["median"] = medians(res["per_seed"])
        res["note"] = __doc__.split("\n\n")[2].strip()
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
