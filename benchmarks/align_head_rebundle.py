"""A second pass of the alignment's head fit (:func:`mitsuface.structure_fit.further_pass`): the
cameras re-bundled on the first pass's head, the structure triangulated again and the head
re-fitted, against the first pass alone.

    .venv/bin/python benchmarks/align_head_rebundle.py --seeds 95,100-109 \
        --first 'runs/bench/align_head_fit/seed{seed:04d}' \
        --capture 'runs/bench/refine_captures/seed{seed:04d}_1024' \
        --work runs/bench/align_head_rebundle --out benchmarks/results/align_head_rebundle.json

``--first`` is a finished alignment with its one-pass ``head.ply`` (``benchmarks/align_head_fit.py``
copies, or a ``mitsuface align`` run of session 26); it is copied to ``WORK/seedNNNN`` (the
original is not touched), the bundled poses kept in ``poses_bundle/``, and one further pass run
on the copy: the same computation as ``fit_head_to_structure(passes=2)`` with its first pass
taken from the copy instead of recomputed. Each view's camera errors (``mitsuface evaluate --run``,
relative to the new ``head.ply``: ``*_head_aligned`` the vertex-matched frame, ``*_scan_aligned``
the scan-to-mesh frame; ``identity_head`` relative to the identity-fitted head) and the face-crop
medians of both heads, per seed and as medians (``median_all``, ``median_without_dev`` without
the development seed 95), with the first pass's numbers from the copy's own evaluation under
``"first_pass"``. Seconds per stage in each run's ``head_fit.json`` ``"passes"`` (under load when
other work shares the cores).
"""
import argparse
import json
import shutil
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "benchmarks"))

from align_head_fit import KEYS, VIEWS, _seeds, crop_median, run_seeds  # noqa: E402


def evaluated(run: Path, truth: Path, t) -> dict:
    from mitsuface.evaluate import evaluate_run
    from mitsuface.project_photons import fitted_head
    from mitsuface.synth import write_mesh_files
    ev = evaluate_run(run, truth)
    write_mesh_files(fitted_head(run, t), run, "identity_head")
    return {"crop_median_mm": {"identity_head": crop_median(run / "identity_head.ply", truth),
                               "head_ply": crop_median(run / "head.ply", truth)},
            "head_ply": {v: {k: ev["views"][v][k] for k in KEYS} for v in VIEWS if v in ev["views"]},
            "identity_head": {v: {k: ev["identity_head"]["views"][v][k] for k in KEYS}
                              for v in VIEWS if v in ev["identity_head"]["views"]}}


def one(seed: int, first: Path, capture: Path, work: Path, t) -> dict:
    from mitsuface.evaluate import load_mesh_file
    from mitsuface.project_photons import fitted_head
    from mitsuface.structure_fit import finish_head, further_pass
    dst = work / f"seed{seed:04d}"
    if dst.exists():
        shutil.rmtree(dst)
    shutil.copytree(first, dst)
    truth = capture / "truth"
    before = evaluated(dst, truth, t)
    views = json.loads((dst / "bundle.json").read_text())["bundled_views"]
    (dst / "poses_bundle").mkdir()
    for v in views:
        shutil.copyfile(dst / "poses" / f"{v}.json", dst / "poses_bundle" / f"{v}.json")
    info = json.loads((dst / "head_fit.json").read_text())
    info = {k: info[k] for k in ("points", "iterations", "seconds") if k in info}
    head = fitted_head(dst, t)
    t0 = time.time()
    D, rec = further_pass(dst, capture, t, head, head.with_vertices(load_mesh_file(dst / "head.ply").vertices))
    info = finish_head(dst, t, head, D, {**info, "passes": [rec]})
    return {"seed": seed, "head_fit": info, "wall_s_this_call": round(time.time() - t0, 1),
            **evaluated(dst, truth, t), "first_pass": before}


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", required=True, help="e.g. 95,100-109")
    ap.add_argument("--first", required=True, help="one-pass run with head.ply per seed, {seed} formatted")
    ap.add_argument("--capture", required=True, help="synthetic capture per seed, {seed} formatted")
    ap.add_argument("--work", required=True, help="folder for the copied runs")
    ap.add_argument("--out", required=True, help="JSON result (seeds already in it are kept)")
    a = ap.parse_args()
    from mitsuface.template import load_template
    t = load_template("makehuman")
    def report(r):
        f = [[x["head_ply"][v]["position_error_mm_scan_aligned"] for v in VIEWS[:3]] for x in (r["first_pass"], r)]
        print(f"seed {r['seed']}: crop {r['first_pass']['crop_median_mm']['head_ply']} -> "
              f"{r['crop_median_mm']['head_ply']} mm, camera centre (scan frame) front/L45/R45 "
              f"{f[0]} -> {f[1]} mm", flush=True)
    run_seeds(_seeds(a.seeds), Path(a.out), report,
              lambda s: one(s, Path(a.first.format(seed=s)), Path(a.capture.format(seed=s)), Path(a.work), t),
              (("", lambda r: r), ("first_pass_", lambda r: r["first_pass"])))


if __name__ == "__main__":
    main()
