"""The alignment's head moved onto its bundle's structure (:mod:`mitsuface.structure_fit`): the
cameras relative to that head against relative to the identity-fitted head, and both heads'
face-crop scan-to-mesh error.

    .venv/bin/python benchmarks/align_head_fit.py --seeds 95,100-109 \
        --align 'runs/bench/align1024/seed{seed:04d}' \
        --capture 'runs/bench/refine_captures/seed{seed:04d}_1024' \
        --work runs/bench/align_head_fit --out benchmarks/results/align_head_fit.json

Per seed a finished, bundled ``mitsuface align`` run is copied to ``WORK/seedNNNN`` (the original
is not touched), :func:`mitsuface.structure_fit.fit_head_to_structure` writes its ``head.ply``
there (the stage `mitsuface align` runs after its bundle since session 26), and
:func:`mitsuface.evaluate.evaluate_run` gives each view's camera errors relative to
``head.ply`` (``*_head_aligned``: the vertex-matched frame; ``*_scan_aligned``: the frame the
scan-to-mesh error is measured in) and relative to the identity-fitted head
(``"identity_head"``). The heads' face-crop medians are the geometry protocol's
(:func:`mitsuface.evaluate.evaluate_geometry`, ICP onto the truth). The cameras are the
alignment's in both: only the head differs. JSON: per seed, and medians per view over the seeds
(``median_all`` and ``median_without_dev``, the development seed 95 left out). Seconds per stage
are in each run's ``head_fit.json`` (under load when other work shares the cores).
"""
import argparse
import json
import shutil
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

VIEWS = ("front", "left45", "right45", "left90", "right90")
KEYS = ("rotation_error_deg_head_aligned", "position_error_mm_head_aligned",
        "rotation_error_deg_scan_aligned", "position_error_mm_scan_aligned")
DEV_SEEDS = (95,)


def _seeds(text: str) -> list:
    out = []
    for part in text.split(","):
        a, _, b = part.partition("-")
        out += list(range(int(a), int(b) + 1)) if b else [int(a)]
    return out


def crop_median(mesh_file: Path, truth: Path) -> float:
    """Face-crop median (mm) by ``mitsuface evaluate``'s protocol (as benchmarks/refine.py)."""
    from mitsuface.evaluate import evaluate_cli
    return round(float(evaluate_cli(mesh_file, truth)["geometry"]["median_mm"]), 4)


def one(seed: int, align: Path, capture: Path, work: Path, t, passes: int | None = None) -> dict:
    from mitsuface.evaluate import evaluate_run
    from mitsuface.project_photons import fitted_head
    from mitsuface.structure_fit import fit_head_to_structure
    from mitsuface.synth import write_mesh_files
    dst = work / f"seed{seed:04d}"
    if not dst.is_dir():
        shutil.copytree(align, dst, ignore=shutil.ignore_patterns("head.ply", "head.obj",
                                                                 "head_fit.json", "head_displacement.npy"))
    t0 = time.time()
    info = fit_head_to_structure(dst, capture, t, passes=passes)
    wall = time.time() - t0
    truth = capture / "truth"
    ev = evaluate_run(dst, truth)
    write_mesh_files(fitted_head(dst, t), dst, "identity_head")
    rec = {"seed": seed, "head_fit": info, "wall_s_this_call": round(wall, 1),
           "gauge_head": ev["head_gauge"]["head"],
           "crop_median_mm": {"identity_head": crop_median(dst / "identity_head.ply", truth),
                              "head_ply": crop_median(dst / "head.ply", truth)},
           "head_ply": {v: {k: ev["views"][v][k] for k in KEYS} for v in VIEWS if v in ev["views"]},
           "identity_head": {v: {k: ev["identity_head"]["views"][v][k] for k in KEYS}
                             for v in VIEWS if v in ev["identity_head"]["views"]}}
    return rec


def medians(rows: list) -> dict:
    out = {}
    for head in ("identity_head", "head_ply"):
        out[head] = {v: {k: round(float(np.median([r[head][v][k] for r in rows if v in r[head]])), 3)
                         for k in KEYS} for v in VIEWS if any(v in r[head] for r in rows)}
        out[head]["crop_median_mm"] = round(float(np.median([r["crop_median_mm"][head] for r in rows])), 4)
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", required=True, help="e.g. 95,100-109")
    ap.add_argument("--align", required=True, help="alignment run per seed, {seed} formatted")
    ap.add_argument("--capture", required=True, help="synthetic capture per seed, {seed} formatted")
    ap.add_argument("--work", required=True, help="folder for the copied runs")
    ap.add_argument("--out", required=True, help="JSON result")
    ap.add_argument("--passes", type=int, default=None,
                    help="head-fit passes (default structure_fit.PASSES; session 26's results: 1)")
    a = ap.parse_args()
    from mitsuface.template import load_template
    t = load_template("makehuman")
    def report(r):
        f = {h: [r[h][v]["position_error_mm_scan_aligned"] for v in VIEWS[:3]] for h in ("identity_head", "head_ply")}
        print(f"seed {r['seed']}: crop {r['crop_median_mm']['identity_head']} -> {r['crop_median_mm']['head_ply']} "
              f"mm, camera centre (scan frame) front/L45/R45 {f['identity_head']} -> {f['head_ply']} mm", flush=True)
    run_seeds(_seeds(a.seeds), Path(a.out), report, lambda s: one(
        s, Path(a.align.format(seed=s)), Path(a.capture.format(seed=s)), Path(a.work), t, a.passes))


def run_seeds(seeds, out: Path, report, make_row, medians_of=(("", lambda r: r),)) -> None:
    """``make_row(seed)`` for every seed not yet in ``out`` (JSON ``{"runs": [...]}``, rewritten
    atomically after each with the seeds sorted, ``report(row)`` printed); per ``(prefix, pick)``
    of ``medians_of`` the :func:`medians` of ``pick(row)`` over all seeds (``<prefix>median_all``)
    and without :data:`DEV_SEEDS` (``<prefix>median_without_dev``)."""
    res = json.loads(out.read_text()) if out.is_file() else {"runs": []}
    done = {r["seed"] for r in res["runs"]}
    for s in seeds:
        if s in done:
            continue
        r = make_row(s)
        res["runs"].append(r)
        report(r)
        res["runs"].sort(key=lambda x: x["seed"])
        rest = [x for x in res["runs"] if x["seed"] not in DEV_SEEDS]
        for prefix, pick in medians_of:
            res[f"{prefix}median_all"] = medians([pick(x) for x in res["runs"]])
            if rest:
                res[f"{prefix}median_without_dev"] = medians([pick(x) for x in rest])
        res["dev_seeds"] = list(DEV_SEEDS)
        tmp = out.with_suffix(".tmp")
        tmp.write_text(json.dumps(res, indent=1))
        tmp.replace(out)


if __name__ == "__main__":
    main()
