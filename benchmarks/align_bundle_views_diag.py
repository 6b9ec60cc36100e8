"""Diagnostic: the alignment's bundle adjustment over another set of views (e.g. all five).

    .venv/bin/python benchmarks/align_bundle_views_diag.py --seeds 77 82 --views front left45 right45 left90 right90 \\
        --work /tmp/fiveview --out benchmarks/results/X.json

Per seed: a copy of ``runs/bench/align1024/seed<S>`` in ``WORK/seed<S>`` with its landmark poses
restored (``poses_landmarks`` of an alignment that bundled already; ``--work runs/bench/align1024``
evaluates the alignments themselves), every view of ``--views``
marked as taking part (profiles placed from the pose prior included: ``bundle_aligned`` itself
only bundles views placed from landmarks), then :func:`mitsuface.pipeline.bundle_aligned` with
``bundle_views`` = those views (resumable: a copy that has ``bundle.json`` is only evaluated),
then :func:`mitsuface.evaluate.evaluate_run` against ``runs/bench/refine_captures/seed<S>_1024/truth``:
rotation, translation and camera-centre error before (``poses_landmarks``) and after, raw and
relative to the fitted head, and where profiles joined through the gate the front/±45° bundle
before they did (``three_view``). Seconds are the bundle's (0 when reused). Not a default: README
"Bundle adjustment in the alignment".

With ``--gate DEG`` it runs the alignment's own bundle instead (nothing marked: the front and
±45° bundle, then the profile gate of :func:`mitsuface.pipeline.gated_profiles` at DEG, 0: no
profile joins, the default; README "Profiles in the bundle") and reports every view of ``--views``.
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


def prepare(src: Path, work: Path, views, mark: bool = True) -> None:
    shutil.copytree(src, work)
    (work / "bundle.json").unlink(missing_ok=True)
    shutil.rmtree(work / "poses_three_view", ignore_errors=True)
    if (work / "poses_landmarks").is_dir():
        for f in (work / "poses_landmarks").glob("*.json"):
            shutil.copyfile(f, work / "poses" / f.name)
        shutil.rmtree(work / "poses_landmarks")
    for v in views if mark else ():
        f = work / "poses" / f"{v}.info.json"
        if f.is_file():
            d = json.loads(f.read_text())
            d["source_aligned"], d["source"] = d.get("source"), "landmarks"
            f.write_text(json.dumps(d))


def regauged_profiles(work: Path, truth: Path, info: dict) -> dict:
    """The joined profiles' errors had the alignment kept its three-view front/±45° and carried
    the profiles onto them (``pipeline.PROFILE_REGAUGE``: ``align_rigid.camera_set_map`` of the
    five-view front/±45° onto the three-view ones, then ``moved_camera``), computed from this
    run's five-view ``poses/`` and ``poses_three_view/`` (``bundle.json`` without a regauge)."""
    from mitsuface.align_rigid import camera_set_map, moved_camera
    from mitsuface.camera import Camera
    from mitsuface.evaluate import head_gauge, pose_record
    gate = info.get("profile_gate") or {}
    if "regauge" in gate:
        return {}
    three = {p.stem: Camera.from_json(p.read_text()) for p in sorted((work / "poses_three_view").glob("*.json"))}
    five = {v: Camera.from_json((work / "poses" / f"{v}.json").read_text()) for v in info["bundled_views"]}
    Q, d, worst = camera_set_map(five, three, list(three))
    tv = json.loads((truth / "views.json").read_text())
    gauge = head_gauge(work, truth)
    out = {v: pose_record(moved_camera(five[v], Q, d), Camera.from_json(tv[v]["camera"]), gauge)
           for v in gate.get("joined", [])}
    out["_worst_residual_deg"] = round(worst, 4)
    return out


def main(argv=None) -> int:
    from mitsuface.evaluate import evaluate_run
    from mitsuface.pipeline import bundle_aligned
    from mitsuface.template import load_template
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, nargs="+", required=True)
    ap.add_argument("--views", nargs="+", default=["front", "left45", "right45", "left90", "right90"])
    ap.add_argument("--work", type=Path, required=True, help="folder for the copies")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--note", default="")
    ap.add_argument("--gate", type=float, default=None,
                    help="run the default bundle with this profile gate (deg) instead")
    a = ap.parse_args(argv)
    t = load_template("makehuman")
    rows = []
    for seed in a.seeds:
        work = a.work / f"seed{seed:04d}"
        if not work.exists():
            prepare(REPO / f"runs/bench/align1024/seed{seed:04d}", work, a.views, mark=a.gate is None)
        cap = REPO / f"runs/bench/refine_captures/seed{seed:04d}_1024"
        t0 = time.perf_counter()
        reused = (work / "bundle.json").is_file()
        if a.gate is None:
            info = bundle_aligned(work, cap, t, list(a.views), progress=False, bundle_views=tuple(a.views))
        else:
            info = bundle_aligned(work, cap, t, list(a.views), progress=False, profile_gate_deg=a.gate)
        ev = evaluate_run(work, cap / "truth")
        rows.append({"seed": seed, "seconds": 0.0 if reused else round(time.perf_counter() - t0, 1),
                     "robust_dropped": (info.get("regauge") or {}).get("robust_dropped"),
                     "bundled_views": info.get("bundled_views"), "profile_gate": info.get("profile_gate"),
                     "before": ev["before_bundle"]["views"], "after": {v: ev["views"][v] for v in a.views}})
        if "three_view_bundle" in ev:     # profiles joined: the front/±45° bundle before they did
            rows[-1]["three_view"] = ev["three_view_bundle"]["views"]
            rows[-1]["regauged_profiles"] = regauged_profiles(work, cap / "truth", info)
        print(seed, {v: (rows[-1]["before"].get(v, rows[-1]["after"][v])["rotation_error_deg_head_aligned"],
                         rows[-1]["after"][v]["rotation_error_deg_head_aligned"]) for v in a.views}, flush=True)
        res = {"benchmark": "align_bundle_views_diag", "note": a.note, "views": a.views, "gate": a.gate,
               "runs": rows}
        a.out.parent.mkdir(parents=True, exist_ok=True)
        tmp = a.out.with_suffix(".tmp")
        tmp.write_text(json.dumps(res, indent=1))
        tmp.replace(a.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
