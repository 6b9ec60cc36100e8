"""`mitsuface refine` over synthetic subjects: scan-to-mesh error before/after, time, memory, ablations.

Subjects: seeds not used while developing (default 21–25), made with ``mitsuface synth --seed N
--size S`` into ``runs/bench/refine_captures/seed00NN_S`` (kept; a finished subject is reused).
Variants (each a ``mitsuface refine`` run in its own process, so its peak memory is its own):

  full        scenes/refine.toml as is (§4.4: front first, then all views; warp + L_sem)
  no_warp     ablation.warp = false   (surrogate textures from the unwarped photos)
  no_sem      ablation.sem = false    (no L_sem)
  front_only  ablation.front_only = true
  no_xview    the config without the --set-weight xview override (L_xview off)

The alignment is computed once per subject (by the first variant) and reused by the others
(``--align-run``), so their wall time excludes it; ``align_s`` is reported separately.
Error: ``evaluate_cli`` (= ``mitsuface evaluate``) of the start mesh (template fitted to the
landmarks by its identity basis) and of each outer iteration's mesh: face-crop median and per
region. Runs are resumable (a finished run is read back, not recomputed).

``python benchmarks/refine.py [--seeds 21-25] [--size 512] [--stereo] [--outer 3] [--iters 40] [--smoke]``
→ benchmarks/results/refine.json (rewritten after every run). Each run also reports the change
from the landmark-fitted start without the metric scale (``reduction_from_landmark_fitted``).

``python benchmarks/refine.py --sem-diag --seeds 21,22 --size 256 --texture-size 512``: the
SEM_LARGESTEPS preset (scenes/refine_sem_largesteps.toml, refined at 192 px) from the existing
alignment runs, with truth cameras and/or truth segmentations substituted (DIAGNOSTIC ONLY, see
:func:`sem_diag`) → refine.json "sem_largesteps_pipeline_diag" (the rest of the file kept).

``python benchmarks/refine.py --camera-diag --seeds 21,22 --size 256 --texture-size 512
[--camera-lr 0.05] [--camera-warmup N] [--camera-only]``: the same setting with the joint camera
refinement off vs on
(:func:`camera_diag`; variants "aligned_truth_seg" and "aligned") → refine.json
"camera_refine_diag".

``python benchmarks/refine.py --anchor-diag --seeds 21,22 --size 256 --texture-size 512
[--diag-variants truth_cams_truth_seg,aligned] [--regularize-to outer,start]
[--anchor-camera-lr 0,0.05 --camera-warmup 100]``: the same setting with the current code (the
diagnoses above predate resolve_intersections), the regularizers anchored at the outer
iteration's start v^k ([run] regularize_to = "outer", the default) and/or at the landmark-fitted
start v⁰ ("start"), optionally with the joint camera refinement (:func:`anchor_diag`) →
refine.json "current_code_diag".
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
CAPTURES = REPO / "runs" / "bench" / "refine_captures"
RUNS = REPO / "runs" / "bench" / "refine"
OUT = REPO / "benchmarks" / "results" / "refine.json"
VARIANTS = {"full": {}, "no_warp": {"warp": False}, "no_sem": {"sem": False},
            "front_only": {"front_only": True}, "no_xview": {}}
#: Variants that drop one of the --set-weight overrides (the rest of the config as "full").
DROP_WEIGHT = {"no_xview": "xview"}


def _toml_value(v):
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(json.dumps(x) for x in v) + "]"
    return json.dumps(v)


def write_config(path: Path, run: dict, ablation: dict, base_config: Path | None = None,
                 weights: dict | None = None) -> Path:
    """The stage config ``base_config`` (default scenes/refine.toml) with [run], [ablation] and
    [weights] values replaced."""
    import tomllib
    base = tomllib.loads(Path(base_config or REPO / "scenes" / "refine.toml").read_text())
    base["run"].update(run)
    base.setdefault("ablation", {}).update(ablation)
    base.setdefault("weights", {}).update(weights or {})
    lines = []
    for table, body in base.items():
        lines.append(f"[{table}]")
        lines += [f"{k} = {_toml_value(v)}" for k, v in body.items()]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n")
    return path


def _code_state() -> dict:
    """git HEAD and the uncommitted files of mitsuface/ (the shared tree changes under us)."""
    def git(*a):
        return subprocess.run(["git", *a], cwd=REPO, capture_output=True, text=True).stdout.strip()
    return {"head": git("rev-parse", "HEAD"),
            "uncommitted": git("status", "--porcelain", "--", "mitsuface", "scenes").splitlines()}


def make_capture(seed: int, size: int, spp: int, stereo: bool = False) -> Path:
    """``mitsuface synth`` of one subject (reused when finished); ``stereo``: with the dual
    camera's second images (``--stereo``), so the alignment gets its metric scale (§3)."""
    folder = CAPTURES / f"seed{seed:04d}_{size}"
    if not (folder / "truth" / "subject.json").is_file():
        subprocess.run([sys.executable, "-m", "mitsuface", "synth", "--seed", str(seed), "--out",
                        str(folder), "--size", str(size), "--spp", str(spp)]
                       + (["--stereo"] if stereo else []), check=True)
    if stereo and not (folder / "capture" / "front_stereo.jpg").is_file():
        raise SystemExit(f"--stereo: {folder} was made without the second images; remove it or "
                         "leave --stereo out")
    return folder


def _geometry_summary(g: dict) -> dict:
    return {"median_mm": round(g["median_mm"], 4), "mean_mm": round(g["mean_mm"], 4),
            "p95_mm": round(g["p95_mm"], 4),
            "regions_median_mm": {k: round(v["median_mm"], 4) for k, v in g["regions"].items()
                                  if v.get("n")}}


def geometry(mesh_file: Path, truth: Path) -> dict:
    """``evaluate_cli`` face-crop / region medians (mm) of ``mesh_file``; with the truth cameras
    also ``"visible"``: the same under the visible-surface protocol (``geometry_visible``)."""
    from mitsuface.evaluate import evaluate_cli
    res = evaluate_cli(mesh_file, truth)
    out = _geometry_summary(res["geometry"])
    if "geometry_visible" in res:
        out["visible"] = _geometry_summary(res["geometry_visible"])
    return out


def run_variant(capture: Path, run: Path, cfg: Path, align_run: Path | None) -> dict:
    cmd = [sys.executable, "-m", "mitsuface", "refine", str(capture), "--out", str(run),
           "--config", str(cfg)]
    if (run / "stages.json").is_file():
        cmd.append("--resume")
    if align_run is not None:
        cmd += ["--align-run", str(align_run)]
    t0 = time.perf_counter()
    p = subprocess.run(cmd, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if p.returncode != 0:
        return {"error": p.stderr.strip().splitlines()[-1] if p.stderr.strip() else f"rc {p.returncode}"}
    log = json.loads((run / "log.json").read_text())
    truth = capture / "truth"
    rec = {"process_wall_s": round(wall, 1), "seconds_total": log["seconds_total"],
           "stage_seconds": log["stage_seconds"], "s_per_iter_median": log["s_per_iter_median"],
           "peak_rss_mib": log["peak_rss_mib"], "validity": log["validity"],
           # the landmark-fitted template (start/landmark_fitted.ply where [run] start moved v⁰)
           "before": geometry(run / "start" / ("landmark_fitted.ply" if (run / "start" / "landmark_fitted.ply").is_file() else "mesh.ply"), truth),
           "outer": [{"views": o["views"], "L_photo_first_last": [o["losses"]["L_photo"][0],
                                                                  o["losses"]["L_photo"][-1]]
                      if o["losses"].get("L_photo") else None,
                      "s_per_iter_median": o["s_per_iter_median"], "validity": o["validity"],
                      "geometry": geometry(run / o["mesh"], truth)} for o in log["outer"]]}
    rec["after"] = rec["outer"][-1]["geometry"]
    if (run / "start" / "landmark_fitted.ply").is_file():
        rec["start_mesh"] = geometry(run / "start" / "mesh.ply", truth)   # v⁰ itself
    rec["reduction"] = round(1 - rec["after"]["median_mm"] / rec["before"]["median_mm"], 4)
    lf = landmark_fitted_start(align_run if align_run is not None else run / "align", run, truth)
    if lf is not None:
        rec["landmark_fitted_start"] = lf
        rec["reduction_from_landmark_fitted"] = round(1 - rec["after"]["median_mm"] / lf["median_mm"], 4)
        if "visible" in lf and "visible" in rec["after"]:
            rec["reduction_from_landmark_fitted_visible"] = round(
                1 - rec["after"]["visible"]["median_mm"] / lf["visible"]["median_mm"], 4)
    cams = camera_pose_errors(run, align_run if align_run is not None else run / "align", truth)
    if cams is not None:
        rec["cameras"] = cams
    reseg = {}                      # [run] resegment_deg / resegment_guard: per prepare_k
    for pj in sorted(run.glob("prepare_*/prepare.json")):
        m = json.loads(pj.read_text())
        got = {k: m[k] for k in ("resegmented", "resegment_rejected") if k in m}
        if got:
            reseg[pj.parent.name] = got
    if reseg:
        rec["resegment"] = reseg
    return rec


def camera_pose_errors(run: Path, align_run: Path, truth: Path) -> dict | None:
    """Per camera set the run used — ``aligned`` (the alignment's poses), ``bundle`` (the bundle
    stage), ``prepare_k`` (the cameras outer iteration k rendered with: re-aligned or re-bundled)
    — and view: rotation (deg), translation and camera-centre error (mm) against the truth camera,
    in the truth head frame (``evaluate.head_gauge`` of the alignment's fitted head, as
    ``mitsuface evaluate --run`` reports ``*_head_aligned``). None without truth cameras/gauge."""
    from mitsuface.camera import Camera
    from mitsuface.evaluate import gauge_camera, head_gauge, pose_errors
    vj = truth / "views.json"
    gauge = head_gauge(align_run, truth) if vj.is_file() else None
    if gauge is None:
        return None
    tv = json.loads(vj.read_text())
    sets = {"aligned": lambda v: align_run / "poses" / f"{v}.json",
            "bundle": lambda v: run / "bundle" / "poses" / f"{v}.json"}
    for d in sorted(run.glob("prepare_*")):
        sets[d.name] = (lambda d: lambda v: d / f"{v}_camera.json")(d)
    out = {}
    for name, path in sets.items():
        rec = {}
        for v in tv:
            f = path(v)
            if not f.is_file():
                continue
            g = gauge_camera(Camera.from_json(f.read_text()), gauge["R"], gauge["t"])
            deg, mm, t_mm = pose_errors(g, Camera.from_json(tv[v]["camera"]))
            rec[v] = {"rotation_deg": round(deg, 3), "translation_mm": round(t_mm, 2),
                      "position_mm": round(mm, 2)}
        if rec:
            out[name] = rec
    return out


def landmark_fitted_start(align_run: Path, run: Path, truth: Path) -> dict | None:
    """The issue's reference: the template fitted by its identity basis (``identity.json``)
    *without* the metric scale of the dual camera (the start mesh v⁰ of the run is the scaled
    one). Written to ``run/landmark_fitted_start.ply`` (and .obj) and measured like every other mesh; None
    when the alignment has no identity fit."""
    if not (align_run / "identity.json").is_file():
        return None
    from mitsuface.project_photons import fitted_head
    from mitsuface.synth import write_mesh_files
    from mitsuface.template import load_template
    t = load_template(json.loads((align_run / "summary.json").read_text()).get("template", "makehuman"))
    write_mesh_files(fitted_head(align_run, t, metric=False), run, stem="landmark_fitted_start")
    return geometry(run / "landmark_fitted_start.ply", truth)


def _visible_summary(rs: list) -> dict:
    """The visible-surface protocol's counterparts of :func:`summarize`'s reductions (subjects
    whose records have them): median and smallest reduction from the landmark-fitted start, and
    the regions whose visible median did not fall below it."""
    vs = [r for r in rs if "reduction_from_landmark_fitted_visible" in r]
    if not vs or len(vs) != len(rs):
        return {}
    red = [r["reduction_from_landmark_fitted_visible"] for r in vs]
    worse = sorted({f"{k} (seed {r['seed']})" for r in vs
                    for k, a in r["after"]["visible"]["regions_median_mm"].items()
                    if a >= r["landmark_fitted_start"]["visible"]["regions_median_mm"].get(k, -np.inf)})
    return {"visible": {
        "landmark_fitted_median_mm": round(float(np.median(
            [r["landmark_fitted_start"]["visible"]["median_mm"] for r in vs])), 4),
        "after_median_mm": round(float(np.median([r["after"]["visible"]["median_mm"] for r in vs])), 4),
        "reduction_from_landmark_fitted_median": round(float(np.median(red)), 4),
        "reduction_from_landmark_fitted_min": round(float(min(red)), 4),
        "regions_not_below_landmark_fitted": worse}}


def summarize(runs: list) -> dict:
    """Per variant: median over subjects of before/after medians and reduction, regions that
    did not fall, flipped / new self-intersecting counts, s/iteration, peak memory."""
    out = {}
    for name in VARIANTS:
        rs = [r for r in runs if r["variant"] == name and "after" in r]
        if not rs:
            continue
        regions = sorted({k for r in rs for k in r["before"]["regions_median_mm"]})
        worse = sorted({k for r in rs for k in regions
                        if r["after"]["regions_median_mm"].get(k, np.inf)
                        >= r["before"]["regions_median_mm"].get(k, -np.inf)})
        lf = [r for r in rs if "landmark_fitted_start" in r]
        worse_lf = sorted({f"{k} (seed {r['seed']})" for r in lf for k in regions
                           if r["after"]["regions_median_mm"].get(k, np.inf)
                           >= r["landmark_fitted_start"]["regions_median_mm"].get(k, -np.inf)})
        out[name] = {"subjects": len(rs),
                     "before_median_mm": round(float(np.median([r["before"]["median_mm"] for r in rs])), 4),
                     "after_median_mm": round(float(np.median([r["after"]["median_mm"] for r in rs])), 4),
                     "reduction_median": round(float(np.median([r["reduction"] for r in rs])), 4),
                     **({"reduction_from_landmark_fitted_median": round(float(np.median(
                         [r["reduction_from_landmark_fitted"] for r in rs])), 4)}
                        if all("reduction_from_landmark_fitted" in r for r in rs) else {}),
                     "regions_not_improved_in_some_subject": worse,
                     **({"regions_not_below_landmark_fitted": worse_lf} if lf else {}),
                     **_visible_summary(rs),
                     "flipped_triangles_max": max(r["validity"]["flipped_triangles"] for r in rs),
                     "new_self_intersecting_pairs_max": max(r["validity"]["new_self_intersecting_pairs"] for r in rs),
                     **({"self_intersecting_pairs_within_parts_max": max(
                         r["validity"]["self_intersecting_pairs_within_parts"] for r in rs)}
                        if all("self_intersecting_pairs_within_parts" in r["validity"] for r in rs) else {}),
                     "s_per_iter_median": round(float(np.median([r["s_per_iter_median"] for r in rs])), 3),
                     "seconds_total_median": round(float(np.median([r["seconds_total"] for r in rs])), 1),
                     "peak_rss_mib_max": max(r["peak_rss_mib"] for r in rs)}
    return out


DIAG_KEY = "sem_largesteps_pipeline_diag"
#: --sem-diag variants: (cameras, photo segmentations, [align] realign_iters, [run] views).
DIAG_VARIANTS = {"aligned": ("aligned", "photo", None, None),
                 "aligned_norealign": ("aligned", "photo", 0, None),
                 "truth_cams": ("truth", "photo", 0, None),
                 "truth_cams_truth_seg": ("truth", "truth", 0, None),
                 "aligned_truth_seg": ("aligned", "truth", None, None),
                 "aligned_truth_seg_norealign": ("aligned", "truth", 0, None),
                 "aligned_truth_seg_no90": ("aligned", "truth", None, ["front", "left45", "right45"]),
                 "aligned_no90": ("aligned", "photo", None, ["front", "left45", "right45"]),
                 "truth_cams_no90": ("truth", "photo", 0, ["front", "left45", "right45"])}


def diag_align_run(src: Path, capture: Path, dst: Path, cams: str, seg: str) -> Path:
    """DIAGNOSTIC ONLY (never the method): a copy of the finished alignment run ``src`` with the
    truth cameras (``truth/views.json``) in ``poses/`` and/or the truth labels
    (``truth_to_seg(truth/labels_<view>.png)``) as the photo segmentations. The identity fit
    (``identity.json``, hence the start mesh v⁰) is kept, so every variant starts from the same v⁰.
    v⁰ lives in the alignment's frame, not the truth's: the truth cameras are moved into it by the
    rigid transform v⁰ → truth of the evaluation protocol (``geometry_errors``: ICP on the face
    crop), R_c' = R_c R, t_c' = R_c t + t_c. ``diag.json``: per view the median / p95 distance (px)
    between v⁰'s vertices projected by the aligned and by the truth camera."""
    import shutil
    import cv2
    from mitsuface.camera import Camera
    from mitsuface.segment_face import truth_to_seg
    from mitsuface.template import load_template
    if (dst / "summary.json").is_file():
        return dst
    if dst.exists():
        shutil.rmtree(dst)
    shutil.copytree(src, dst)
    from mitsuface.evaluate import geometry_errors, load_mesh_file
    from mitsuface.project_photons import fitted_head
    truth = capture / "truth"
    views = json.loads((truth / "views.json").read_text())
    t = load_template("makehuman")
    names = t.region_names
    v0 = fitted_head(src, t)
    ge = geometry_errors(v0, load_mesh_file(truth / "mesh.ply"))
    R, tt = np.asarray(ge.R, np.float64), np.asarray(ge.t, np.float64)
    diag = {"v0_to_truth": {"R": R.tolist(), "t": tt.tolist(), "s": ge.s}, "camera_px": {}}

    def proj(c, X):
        x = (X @ c.R.T + c.t) @ c.K.T
        return x[:, :2] / x[:, 2:]
    for pose in sorted((dst / "poses").glob("*.json")):
        v = pose.name[:-5]
        if v.endswith(".info") or v not in views:
            continue
        if cams == "truth":
            ca = Camera.from_json(pose.read_text())
            ct = Camera.from_json(views[v]["camera"])
            ct = Camera(ct.K, ct.width, ct.height, ct.R @ R, ct.R @ tt + ct.t)
            d = np.linalg.norm(proj(ca, v0.vertices.astype(np.float64))
                               - proj(ct, v0.vertices.astype(np.float64)), axis=1)
            diag["camera_px"][v] = {"median": round(float(np.median(d)), 2),
                                    "p95": round(float(np.percentile(d, 95)), 2),
                                    "image_px": ct.width}
            pose.write_text(ct.to_json())
        if seg == "truth":
            labels = cv2.imread(str(truth / f"labels_{v}.png"), cv2.IMREAD_UNCHANGED)
            cv2.imwrite(str(dst / "segmentation" / f"{v}_photo.png"), truth_to_seg(labels, names))
    (dst / "diag.json").write_text(json.dumps(diag, indent=1))
    return dst


def _diag_base(a):
    """(the preset's tables, the [run] overrides of the diagnoses) from the CLI arguments."""
    import tomllib
    base = tomllib.loads((REPO / "scenes" / "refine_sem_largesteps.toml").read_text())
    run_over = {"size": a.refine_size or 192, "texture_size": a.texture_size, "render_spp": 4}
    if a.outer_diag:
        run_over["outer"] = a.outer_diag
    return base, run_over


def _diag_subjects(a):
    """(seed, capture, alignment run) for every --seeds subject with a finished alignment under
    ``RUNS/<--align-tag>/full/seedNNNN/align`` (the --sem-diag / --camera-diag inputs)."""
    from mitsuface.cli import _parse_seeds
    for seed in _parse_seeds(a.seeds):
        capture = CAPTURES / f"seed{seed:04d}_{a.size}"
        src = RUNS / a.align_tag / "full" / f"seed{seed:04d}" / "align"
        if not (src / "summary.json").is_file():
            print(f"seed {seed}: no finished alignment run at {src}; skipped", flush=True)
            continue
        yield seed, capture, src


def _diag_config(base: dict, run_over: dict, views, realign, weights: dict | None = None) -> dict:
    """A copy of the preset's tables with the diagnosis overrides ([run], views, realign, weights)."""
    cfgd = json.loads(json.dumps(base))
    cfgd["run"].update(run_over)
    cfgd["weights"].update(weights or {})
    if views is not None:
        cfgd["run"]["views"] = views
    if realign is not None:
        cfgd["align"]["realign_iters"] = realign
    return cfgd


def _write_toml(path: Path, cfgd: dict) -> Path:
    """Write the tables ``cfgd`` ({table: {key: value}}) as a stage config TOML at ``path``."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(f"[{t}]\n" + "\n".join(f"{k} = {_toml_value(v)}" for k, v in b.items())
                              for t, b in cfgd.items()) + "\n")
    return path


def _store_run(key: str, res: dict, rec: dict, same) -> None:
    """Put ``rec`` into ``res["runs"]`` in place of the records ``same(r)`` selects and write
    refine.json[``key``] = res (the rest of the file re-read and kept)."""
    res["runs"] = [r for r in res["runs"] if not same(r)]
    res["runs"].append(rec)
    data = json.loads(OUT.read_text()) if OUT.is_file() else {}
    data[key] = res
    OUT.write_text(json.dumps(data, indent=1))


def _run_message(rec: dict, detail: str) -> str:
    """One progress line of a finished diagnosis run: the median per outer iteration + detail."""
    return (f"median {rec['before']['median_mm']} -> "
            + " -> ".join(str(o["geometry"]["median_mm"]) for o in rec["outer"]) + f" mm, {detail}")


def sem_diag(a) -> None:
    """Why SEM_LARGESTEPS helps with truth cameras + truth segmentations
    (benchmarks/refine_multiview.py) but not in ``mitsuface refine``: the preset
    (scenes/refine_sem_largesteps.toml) at a small setting from each subject's existing alignment
    run, with the cameras and/or the photo segmentations replaced by the truth
    (:func:`diag_align_run`). Written to refine.json under DIAG_KEY (the rest of the file kept)."""
    base, run_over = _diag_base(a)
    root = RUNS / "sem_diag"
    data = json.loads(OUT.read_text()) if OUT.is_file() else {}
    res = data.get(DIAG_KEY) or {"runs": []}
    res.update({"config": "scenes/refine_sem_largesteps.toml", "run_overrides": run_over,
                "capture_size": a.size, "code": _code_state(),
                "align_source": a.align_tag,
                "note": "diagnostic only: truth cameras / truth segmentations are substituted in a "
                        "copy of the alignment run (benchmarks/refine.py diag_align_run); the start "
                        "mesh (identity fit of the alignment) is the same for every variant"})
    for seed, capture, src in _diag_subjects(a):
        for name in a.diag_variants.split(","):
            cams, seg, realign, views = DIAG_VARIANTS[name]
            cfgd = _diag_config(base, run_over, views, realign)
            cfg = _write_toml(root / name / "refine.toml", cfgd)
            align = src if (cams, seg) == ("aligned", "photo") else diag_align_run(
                src, capture, root / "align" / f"seed{seed:04d}_{cams}_{seg}", cams, seg)
            run = root / name / f"seed{seed:04d}"
            load0 = os.getloadavg()
            rec = run_variant(capture, run, cfg, align)
            if (align / "diag.json").is_file():
                rec["substitution"] = json.loads((align / "diag.json").read_text())
            rec.update({"seed": seed, "variant": name, "cameras": cams, "seg_photo": seg,
                        "realign_iters": cfgd["align"]["realign_iters"], "views": cfgd["run"]["views"],
                        "run": str(run.relative_to(REPO)),
                        "loadavg_before": [round(x, 2) for x in load0],
                        "loadavg_after": [round(x, 2) for x in os.getloadavg()]})
            rec["under_load"] = max(rec["loadavg_before"][0], rec["loadavg_after"][0]) > 2.5
            _store_run(DIAG_KEY, res, rec, lambda r: r["seed"] == seed and r["variant"] == name)
            msg = rec["error"] if "error" in rec else _run_message(rec, (
                f"jaw_profile {rec['before']['regions_median_mm'].get('jaw_profile')} -> "
                f"{rec['after']['regions_median_mm'].get('jaw_profile')}, flipped "
                f"{rec['validity']['flipped_triangles']}, {rec['seconds_total']} s"))
            print(f"seed {seed} {name}: {msg}", flush=True)


CAM_KEY = "camera_refine_diag"
#: The alignment runs the diagnoses start from (runs/bench/refine/<tag>/full/seedNNNN/align).
DEFAULT_ALIGN_TAG = "s256_r192_o2_i8"
ANCHOR_KEY = "current_code_diag"


def _xview_form() -> str:
    from mitsuface.cross_view import XVIEW_FORM
    return XVIEW_FORM


def anchor_diag(a) -> None:
    """[run] regularize_to "outer" vs "start" in the --sem-diag setting (SEM_LARGESTEPS preset,
    small sizes, from the existing alignment runs; ``--diag-variants`` picks the truth
    substitutions, DIAGNOSTIC ONLY for the truth ones). Written to refine.json under
    :data:`ANCHOR_KEY` (the rest of the file kept); runs under runs/bench/refine/anchor_diag/."""
    base, run_over = _diag_base(a)
    fresh = a.align_tag != DEFAULT_ALIGN_TAG
    root = RUNS / ("anchor_diag" if not fresh else f"anchor_diag_{a.align_tag}")
    subst = RUNS / "sem_diag" / ("align" if not fresh else f"align_{a.align_tag}")
    data = json.loads(OUT.read_text()) if OUT.is_file() else {}
    res = data.get(ANCHOR_KEY) or {"runs": []}
    res.update({"config": "scenes/refine_sem_largesteps.toml", "run_overrides": run_over,
                "capture_size": a.size, "code": _code_state()})
    for seed, capture, src in _diag_subjects(a):
        for name in a.diag_variants.split(","):
            cams, seg, realign, views = DIAG_VARIANTS[name]
            align = src if (cams, seg) == ("aligned", "photo") else diag_align_run(
                src, capture, subst / f"seed{seed:04d}_{cams}_{seg}", cams, seg)
            for reg, cam_lr, xv in [(r, float(c), float(x)) for r in a.regularize_to.split(",")
                                    for c in a.anchor_camera_lr.split(",")
                                    for x in a.anchor_xview.split(",")]:
                wts = {"camera_lr": cam_lr, "camera_warmup": a.camera_warmup} if cam_lr > 0 else {}
                if xv > 0:
                    wts["xview"] = xv
                cfgd = _diag_config(base, {**run_over, "regularize_to": reg}, views, realign, wts)
                tag = (f"{name}_{reg}" + (f"_cam{cam_lr:g}_w{a.camera_warmup}" if cam_lr > 0 else "")
                       + (f"_xv{xv:g}_pp" if xv > 0 else ""))
                cfg = _write_toml(root / tag / "refine.toml", cfgd)
                run = root / tag / f"seed{seed:04d}"
                load0 = os.getloadavg()
                rec = run_variant(capture, run, cfg, align)
                rec.update({"seed": seed, "variant": name, "regularize_to": reg,
                            "align_source": a.align_tag, "camera_lr": cam_lr, "camera_warmup": a.camera_warmup if cam_lr > 0 else 0,
                            "xview": xv, "xview_form": _xview_form() if xv > 0 else None,
                            "code_head": res["code"]["head"],
                            "cameras": cams, "seg_photo": seg,
                            "realign_iters": cfgd["align"]["realign_iters"],
                            "views": cfgd["run"]["views"], "run": str(run.relative_to(REPO)),
                            "loadavg_before": [round(x, 2) for x in load0],
                            "loadavg_after": [round(x, 2) for x in os.getloadavg()]})
                _store_run(ANCHOR_KEY, res, rec, lambda r: (
                    r["seed"] == seed and r["variant"] == name and r["regularize_to"] == reg
                    and r.get("align_source", DEFAULT_ALIGN_TAG) == a.align_tag
                    and r.get("camera_lr", 0.0) == cam_lr
                    and r.get("camera_warmup", 0) == rec["camera_warmup"]
                    and r.get("xview", 0.0) == xv
                    and r.get("xview_form") == rec["xview_form"]))
                msg = rec["error"] if "error" in rec else _run_message(rec, (
                    f"regions {rec['after']['regions_median_mm']}, flipped "
                    f"{rec['validity']['flipped_triangles']}, {rec['seconds_total']} s"))
                print(f"seed {seed} {tag}: {msg}", flush=True)


def camera_errors(run: Path, capture: Path) -> dict:
    """Camera error vs the truth of a finished refine run, per view (px at the capture size,
    degrees, mm; :func:`mitsuface.refine_geometry.camera_error` over all mesh vertices).

    The truth cameras (``truth/views.json``) are moved into the frame of the mesh the cameras
    belong to by the evaluation's rigid map of that mesh onto the truth (``geometry_errors``, ICP
    on the face crop): ``before`` = the alignment poses (``align/poses``) with the start mesh v⁰,
    ``outer`` = per outer iteration k the cameras after refine_k (``refine_k/cameras``, else the
    prepared ``prepare_k`` cameras: runs without camera refinement) with that iteration's mesh;
    ``after_in_start_frame`` = the last cameras in v⁰'s frame with v⁰'s vertices (the camera
    motion alone, not mixed with the mesh's deformation and its ICP frame)."""
    from mitsuface.camera import Camera
    from mitsuface.evaluate import geometry_errors, load_mesh_file
    from mitsuface.refine_geometry import camera_error
    truth = capture / "truth"
    tv = json.loads((truth / "views.json").read_text())
    tmesh = load_mesh_file(truth / "mesh.ply")

    def frame(mesh_file):
        m = load_mesh_file(mesh_file)
        ge = geometry_errors(m, tmesh)
        return m.vertices.astype(np.float64), np.asarray(ge.R, np.float64), np.asarray(ge.t, np.float64)

    frames = {}

    def errs(cams: dict, mesh_file):
        if mesh_file not in frames:
            frames[mesh_file] = frame(mesh_file)
        P, R, t = frames[mesh_file]
        out = {}
        for v, c in cams.items():
            ct = Camera.from_json(tv[v]["camera"])
            ct = Camera(ct.K, ct.width, ct.height, ct.R @ R, ct.R @ t + ct.t)
            out[v] = camera_error(c, ct, P)
        return out
    log = json.loads((run / "log.json").read_text())
    views = log["views"]
    before = errs({v: Camera.from_json((run / "align" / "poses" / f"{v}.json").read_text())
                   for v in views}, run / "start" / "mesh.ply")
    outer = []
    for o in log["outer"]:
        k = o["outer"]
        cams = {}
        for v in o["views"]:
            f = run / f"refine_{k}" / "cameras" / f"{v}.json"
            cams[v] = Camera.from_json((f if f.is_file() else run / f"prepare_{k}" / f"{v}_camera.json").read_text())
        outer.append(errs(cams, run / o["mesh"]))
    return {"before": before, "outer": outer, "after": outer[-1],
            "after_in_start_frame": errs(cams, run / "start" / "mesh.ply")}


def camera_diag(a) -> None:
    """Joint camera refinement (refine_geometry ``Weights.camera_lr``) in the --sem-diag setting:
    for each subject and each of ``--diag-variants`` (default "aligned" = the pipeline as is, and
    "aligned_truth_seg" = aligned cameras + truth segmentations), the SEM_LARGESTEPS preset once
    with camera_lr = 0 and once with ``--camera-lr``, from the existing alignment runs (no
    re-alignment of the capture); face-crop errors, flipped triangles, seconds, and the camera
    error vs the truth before / after (:func:`camera_errors`). Written to refine.json CAM_KEY."""
    base, run_over = _diag_base(a)
    root = RUNS / "camera_diag"
    data = json.loads(OUT.read_text()) if OUT.is_file() else {}
    res = data.get(CAM_KEY) or {"runs": []}
    res.update({"config": "scenes/refine_sem_largesteps.toml", "run_overrides": run_over,
                "capture_size": a.size, "code": _code_state(), "align_source": a.align_tag,
                "camera_lr": a.camera_lr,
                "note": "camera_lr = 0 vs > 0, everything else the preset; camera errors in px at "
                        "the capture size (256), truth cameras moved into each mesh's frame by the "
                        "evaluation's ICP map (benchmarks/refine.py camera_errors); timings under "
                        "load (2 cores shared with other agents; loadavg per run)"})
    for seed, capture, src in _diag_subjects(a):
        for name in a.diag_variants.split(","):
            cams, seg, realign, views = DIAG_VARIANTS[name]
            for lr in ((a.camera_lr,) if a.camera_only else (0.0, a.camera_lr)):
                warm = a.camera_warmup if lr > 0 else 0
                weights = {"camera_lr": lr, **({"camera_warmup": warm} if warm else {})}
                cfgd = _diag_config(base, run_over, views, realign, weights)
                tag = f"{name}_cam{lr:g}" + (f"_w{warm}" if warm else "")
                cfg = _write_toml(root / tag / "refine.toml", cfgd)
                align = src if (cams, seg) == ("aligned", "photo") else diag_align_run(
                    src, capture, RUNS / "sem_diag" / "align" / f"seed{seed:04d}_{cams}_{seg}", cams, seg)
                run = root / tag / f"seed{seed:04d}"
                load0 = os.getloadavg()
                rec = run_variant(capture, run, cfg, align)
                rec.update({"seed": seed, "variant": name, "camera_lr": lr, "camera_warmup": warm,
                            "cameras": cams,
                            "seg_photo": seg, "realign_iters": cfgd["align"]["realign_iters"],
                            "views": cfgd["run"]["views"], "run": str(run.relative_to(REPO)),
                            "loadavg_before": [round(x, 2) for x in load0],
                            "loadavg_after": [round(x, 2) for x in os.getloadavg()]})
                if "after" in rec:
                    rec["camera_error"] = camera_errors(run, capture)
                    log = json.loads((run / "log.json").read_text())
                    rec["camera_correction"] = [o.get("camera_correction", {}) for o in log["outer"]]
                _store_run(CAM_KEY, res, rec, lambda r: (
                    r["seed"] == seed and r["variant"] == name and r["camera_lr"] == lr
                    and r.get("camera_warmup", 0) == warm))
                ce = rec.get("camera_error")
                msg = _run_message(rec, (
                    f"flipped {rec['validity']['flipped_triangles']}, "
                    f"{rec['seconds_total']} s, {rec['s_per_iter_median']} s/it; camera px "
                    + ", ".join(f"{v} {ce['before'][v]['median_px']}->{ce['after'][v]['median_px']}"
                                for v in ce["after"]))) if ce else rec.get("error")
                print(f"seed {seed} {name} camera_lr {lr:g} warmup {warm}: {msg}", flush=True)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", default="21-25")
    ap.add_argument("--size", type=int, default=512, help="capture size (px) of mitsuface synth")
    ap.add_argument("--synth-spp", type=int, default=32)
    ap.add_argument("--stereo", action="store_true",
                    help="captures with the dual camera's second images (mitsuface synth --stereo)")
    ap.add_argument("--refine-size", type=int, default=None, help="[run] size (default: --size)")
    ap.add_argument("--outer", type=int, default=3)
    ap.add_argument("--iters", type=int, default=40)
    ap.add_argument("--texture-size", type=int, default=1024)
    ap.add_argument("--variants", default=",".join(VARIANTS))
    ap.add_argument("--smoke", action="store_true", help="mark the results as a smoke run")
    ap.add_argument("--out", default=str(OUT), help="results JSON of the benchmark mode (its "
                    "diagnosis and timing_* entries are kept)")
    ap.add_argument("--tag", default=None, help="runs/bench/refine/<tag>/ (default from sizes)")
    ap.add_argument("--sem-diag", action="store_true",
                    help="diagnostic of scenes/refine_sem_largesteps.toml (see sem_diag) instead")
    ap.add_argument("--diag-variants", default=",".join(DIAG_VARIANTS))
    ap.add_argument("--align-tag", default=DEFAULT_ALIGN_TAG,
                    help="--sem-diag: reuse runs/bench/refine/<tag>/full/seedNNNN/align")
    ap.add_argument("--outer-diag", type=int, default=None, help="--sem-diag: [run] outer")
    ap.add_argument("--camera-diag", action="store_true",
                    help="--sem-diag setting with the joint camera refinement off vs on (camera_diag)")
    ap.add_argument("--camera-lr", type=float, default=0.05, help="--camera-diag: [weights] camera_lr")
    ap.add_argument("--camera-warmup", type=int, default=0,
                    help="--camera-diag: [weights] camera_warmup of the camera_lr > 0 runs")
    ap.add_argument("--anchor-diag", action="store_true",
                    help="--sem-diag setting with [run] regularize_to outer vs start (anchor_diag)")
    ap.add_argument("--regularize-to", default="outer,start",
                    help="--anchor-diag: the [run] regularize_to values to run")
    ap.add_argument("--anchor-camera-lr", default="0",
                    help="--anchor-diag: [weights] camera_lr values to run (with --camera-warmup)")
    ap.add_argument("--base-config", default=None,
                    help="benchmark mode: the stage config the variants start from (default scenes/refine.toml)")
    ap.add_argument("--set-weight", nargs="*", default=[],
                    help="benchmark mode: [weights] overrides KEY=VALUE (e.g. xview=0.01)")
    ap.add_argument("--set-run", nargs="*", default=[],
                    help="benchmark mode: [run] overrides KEY=VALUE, VALUE in TOML (e.g. sem_label_edges=false)")
    ap.add_argument("--render-spp", type=int, default=None, help="benchmark mode: [run] render_spp")
    ap.add_argument("--views", default=None, help="benchmark mode: [run] views, comma-separated")
    ap.add_argument("--align-from", default=None,
                    help="benchmark mode: reuse the alignments of runs/bench/refine/<TAG>/full/seedNNNN/align")
    ap.add_argument("--align-pattern", default=None,
                    help="benchmark mode: reuse the finished alignment run at this path pattern "
                         "(e.g. runs/bench/metric_scale/heldout/seed{seed:04d})")
    ap.add_argument("--anchor-xview", default="0",
                    help="--anchor-diag: [weights] xview values to run (L_xview, mitsuface.cross_view)")
    ap.add_argument("--camera-only", action="store_true",
                    help="--camera-diag: only the camera_lr > 0 runs (the off runs already measured)")
    a = ap.parse_args()
    if a.anchor_diag:
        if a.diag_variants == ",".join(DIAG_VARIANTS):
            a.diag_variants = "truth_cams_truth_seg,aligned"
        return anchor_diag(a)
    if a.camera_diag:
        if a.diag_variants == ",".join(DIAG_VARIANTS):
            a.diag_variants = "aligned_truth_seg,aligned"
        return camera_diag(a)
    if a.sem_diag:
        return sem_diag(a)
    from mitsuface.cli import _parse_seeds
    seeds = _parse_seeds(a.seeds)
    variants = a.variants.split(",")
    refine_size = a.refine_size or a.size
    tag = a.tag or f"s{a.size}_r{refine_size}_o{a.outer}_i{a.iters}"
    run_cfg = {"outer": a.outer, "iters": a.iters, "size": refine_size, "texture_size": a.texture_size}
    if a.render_spp is not None:
        run_cfg["render_spp"] = a.render_spp
    if a.views:
        run_cfg["views"] = a.views.split(",")
    set_weights = {k: float(v) for k, v in (x.split("=", 1) for x in a.set_weight)}
    import tomllib
    for x in a.set_run:
        k, v = x.split("=", 1)
        run_cfg[k] = tomllib.loads(f"v = {v}")["v"]
    import mitsuba
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from common import cpu_model, jit_target
    result = {"kind": "SMOKE RUN (small settings, proves the script works; not the benchmark)"
              if a.smoke else "benchmark", "smoke": a.smoke, "seeds": seeds, "capture_size": a.size,
              "synth_spp": a.synth_spp, "stereo": a.stereo, "run": run_cfg, "variants": variants, "tag": tag,
              "base_config": str(a.base_config or "scenes/refine.toml"), "set_weights": set_weights,
              "align_from": a.align_from or a.align_pattern,
              "machine": {"cpus": os.cpu_count(), "platform": platform.platform(),
                          "mitsuba": mitsuba.__version__, "variant": "llvm_ad_rgb",
                          "cpu_model": cpu_model(), "jit_target": jit_target()},
              "code": _code_state(),
              "timing_note": "one run per subject and variant (no repetitions); full includes the "
                             "alignment, the ablations reuse it", "runs": []}
    out = Path(a.out)
    keep = {}                       # the diagnoses and timing probes in the same file are kept
    if out.is_file():
        old = json.loads(out.read_text())
        keep = {k: v for k, v in old.items()
                if k in (DIAG_KEY, CAM_KEY, ANCHOR_KEY) or k.startswith("timing_")}
        if old.get("tag") == tag:
            result["runs"] = old.get("runs", [])
    for seed in seeds:
        capture = make_capture(seed, a.size, a.synth_spp, a.stereo)
        align_run = None
        if a.align_from:
            align_run = RUNS / a.align_from / "full" / f"seed{seed:04d}" / "align"
            if not (align_run / "summary.json").is_file():
                raise SystemExit(f"--align-from: no finished alignment at {align_run}")
        elif a.align_pattern:
            align_run = REPO / a.align_pattern.format(seed=seed)
            if not (align_run / "summary.json").is_file():
                raise SystemExit(f"--align-pattern: no finished alignment at {align_run}")
        for name in variants:
            run = RUNS / tag / name / f"seed{seed:04d}"
            cfg = write_config(RUNS / tag / name / "refine.toml", run_cfg, VARIANTS[name],
                               a.base_config, {k: v for k, v in set_weights.items()
                                               if k != DROP_WEIGHT.get(name)})
            load0 = os.getloadavg()
            rec = run_variant(capture, run, cfg, align_run)
            rec.update({"seed": seed, "variant": name, "run": str(run.relative_to(REPO)),
                        "loadavg_before": [round(x, 2) for x in load0],
                        "loadavg_after": [round(x, 2) for x in os.getloadavg()]})
            rec["under_load"] = max(rec["loadavg_before"][0], rec["loadavg_after"][0]) > 2.5
            if align_run is None and "after" in rec:
                align_run = run / "align"
                rec["align_s"] = rec["stage_seconds"].get("align")
            result["runs"] = [r for r in result["runs"] if not (r["seed"] == seed and r["variant"] == name)]
            result["runs"].append(rec)
            result["summary"] = summarize(result["runs"])
            result["loadavg_end"] = [round(x, 2) for x in os.getloadavg()]
            out.parent.mkdir(parents=True, exist_ok=True)
            out.write_text(json.dumps({**result, **keep}, indent=1))
            msg = rec.get("error") or (f"median {rec['before']['median_mm']} -> {rec['after']['median_mm']} mm, "
                                       f"{rec['seconds_total']} s, {rec['s_per_iter_median']} s/iter, "
                                       f"{rec['peak_rss_mib']} MiB, flipped {rec['validity']['flipped_triangles']}")
            print(f"seed {seed} {name}: {msg}", flush=True)


if __name__ == "__main__":
    main()
