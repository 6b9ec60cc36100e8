"""Camera errors of finished `mitsuface refine` runs: the alignment's against the final ones.

    .venv/bin/python benchmarks/refined_cameras.py RUN [RUN ...] --out benchmarks/results/X.json

Each RUN is a refine run folder of a synthetic capture (``stages.json`` names the capture; its
``truth/`` is used). Per run and view, :func:`mitsuface.evaluate.evaluate_run`: the alignment's
pose errors (``RUN/align``; raw and relative to the fitted head) and the final refined cameras'
(``RUN/refine_k/cameras``; raw and relative to the refined head ``refine_k/mesh.ply``), and,
for runs with a start bundle (``RUN/bundle/poses``), those cameras relative to the fitted head
(``start_bundle``: what ``mitsuface align`` ends with since session 18; for an alignment that
bundled them itself, ``RUN/align/poses`` are those and ``align`` is taken from
``RUN/align/poses_landmarks``; ``three_view_bundle``: the same without the profile gate, i.e.
the front/±45° bundle of ``RUN/align/poses_three_view`` where profiles joined, the profiles at
their landmark poses) and, for the alignment
and the start bundle, the worst relative rotation of two of front / ±45°. The summary
gives, per view, the median over runs of rotation (deg), camera centre (mm) and translation (mm)
(raw, ``*_head_aligned`` and ``*_scan_aligned``: relative to the head in the frame its
scan-to-mesh error is measured in), and for the alignment and the refined cameras the median
shared turn and per-view residual of the rotation errors (``common_rotation_*``; for the alignment
over ``RUN/align/poses``, the cameras `mitsuface align` ends with;
:func:`mitsuface.evaluate.common_rotation`).
No timing: this reads finished runs.
"""
import argparse
import json
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

KEYS = ("rotation_error_deg", "position_error_mm", "translation_error_mm")


def _pose_key(k: str) -> bool:
    """One of KEYS, raw, ``*_head_aligned`` or ``*_scan_aligned`` (evaluate.pose_record)."""
    return k.split("_head")[0].split("_scan")[0] in KEYS


def run_row(run: Path) -> dict:
    from mitsuface.evaluate import evaluate_run
    cap = Path(json.loads((run / "stages.json").read_text())["capture"])
    r = evaluate_run(run, cap / "truth")
    row = {"run": str(run), "capture": str(cap), "align": {}, "refined": {},
           "refined_outer": r["refined"]["outer"],
           # the rotation errors' shared part (one turn of the head) and per-view residual
           "common_rotation": {"align": r.get("common_rotation"),
                               "refined": r["refined"].get("common_rotation")}}
    bb = r.get("before_bundle")      # mitsuface align bundled these cameras itself
    landmark = {**r["views"], **bb["views"]} if bb else r["views"]
    for src, views in (("align", landmark), ("refined", r["refined"]["views"])):
        for v, rec in views.items():
            row[src][v] = {k: rec[k] for k in rec if _pose_key(k)}
    truth = json.loads((cap / "truth" / "views.json").read_text())
    if bb:
        row["start_bundle"] = {v: {k: rec[k] for k in rec if _pose_key(k)}
                               for v, rec in r["views"].items()}
        # without the profile gate: the front/±45° bundle, the profiles at their landmark poses
        # (the same as start_bundle where no profile joined)
        tv = r.get("three_view_bundle")
        row["three_view_bundle"] = ({**row["align"], **{v: {k: rec[k] for k in rec if _pose_key(k)}
                                                       for v, rec in tv["views"].items()}}
                                    if tv else dict(row["start_bundle"]))
        tv_folder = "align/poses_three_view" if tv else "align/poses"
        row["pair_rotation_deg"] = {src: worst_pair(run / folder, truth) for src, folder in
                                    (("align", "align/poses_landmarks"), ("start_bundle", "align/poses"),
                                     ("three_view_bundle", tv_folder))}
        bundle = run / "align" / "bundle.json"
        row["profiles_joined"] = ((json.loads(bundle.read_text()).get("profile_gate") or {}).get("joined")
                                  if bundle.is_file() else None)
    elif (run / "bundle" / "poses").is_dir():
        # the start bundle: what `mitsuface align` now ends with (pipeline.bundle_aligned, the
        # same computation); the other views keep their aligned poses
        from mitsuface.camera import Camera
        from mitsuface.evaluate import head_gauge, pose_record
        gauge = head_gauge(run / "align", cap / "truth")
        row["start_bundle"] = dict(row["align"])
        for pf in sorted((run / "bundle" / "poses").glob("*.json")):
            rec = pose_record(Camera.from_json(pf.read_text()),
                              Camera.from_json(truth[pf.stem]["camera"]), gauge)
            row["start_bundle"][pf.stem] = {k: rec[k] for k in rec if _pose_key(k)}
        row["pair_rotation_deg"] = {src: worst_pair(run / folder, truth) for src, folder in
                                    (("align", "align/poses"), ("start_bundle", "bundle/poses"))}
    return row


def worst_pair(folder: Path, truth: dict, views=("front", "left45", "right45")) -> float | None:
    """Largest rotation error (deg) of one camera relative to another among ``views``
    (R_b R_aᵀ against the truth's): how well the cameras agree, whatever the head."""
    from mitsuface.align_rigid import rotation_angle_deg
    from mitsuface.camera import Camera
    cams = {v: Camera.from_json((folder / f"{v}.json").read_text()) for v in views
            if (folder / f"{v}.json").is_file()}
    tr = {v: Camera.from_json(truth[v]["camera"]) for v in cams}
    worst = None
    for i, a in enumerate(cams):
        for b in list(cams)[i + 1:]:
            ang = rotation_angle_deg(cams[b].R @ cams[a].R.T, tr[b].R @ tr[a].R.T)
            worst = ang if worst is None else max(worst, ang)
    return None if worst is None else round(worst, 4)


def summarize(rows) -> dict:
    out = {}
    for src in ("align", "three_view_bundle", "start_bundle", "refined"):
        if not any(src in r for r in rows):
            continue
        views = sorted({v for r in rows if src in r for v in r[src]})
        out[src] = {}
        pairs = [r["pair_rotation_deg"][src] for r in rows if src in r.get("pair_rotation_deg", {})
                 and r["pair_rotation_deg"][src] is not None]
        if pairs:
            out[src]["worst_pair_rotation_deg"] = round(float(np.median(pairs)), 3)
        for v in views:
            recs = [r[src][v] for r in rows if src in r and v in r[src]]
            keys = [k for k in recs[0] if all(k in x for x in recs)]
            out[src][v] = {k: round(float(np.median([x[k] for x in recs])), 3) for k in keys}
            out[src][v]["n"] = len(recs)
    for src in ("align", "refined"):
        for frame in ("head_aligned", "scan_aligned"):
            crs = [(r.get("common_rotation") or {}).get(src) or {} for r in rows]
            crs = [c[frame] for c in crs if c.get(frame)]
            if crs and src in out:
                out[src][f"common_rotation_{frame}"] = {
                    "common_deg": round(float(np.median([c["common_deg"] for c in crs])), 3),
                    "residual_deg": round(float(np.median([x for c in crs for x in c["residual_deg"].values()])), 3),
                    "n": len(crs)}
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("runs", nargs="+", type=Path, help="finished refine run folders")
    ap.add_argument("--out", type=Path, required=True, help="JSON to write")
    ap.add_argument("--note", default="", help="free text stored with the result")
    a = ap.parse_args(argv)
    for r in a.runs:
        if not (r / "stages.json").is_file():
            print(f"refined_cameras.py: '{r}': not a mitsuface refine run (no stages.json)", file=sys.stderr)
            return 2
    rows = [run_row(r) for r in a.runs]
    res = {"benchmark": "refined_cameras", "note": a.note, "runs": rows, "median": summarize(rows)}
    a.out.parent.mkdir(parents=True, exist_ok=True)
    tmp = a.out.with_suffix(".tmp")
    tmp.write_text(json.dumps(res, indent=1))
    tmp.replace(a.out)
    for src, views in res["median"].items():
        for v, m in views.items():
            if isinstance(m, dict):
                print(src, v, {k: m[k] for k in m if k != "n"}, "n =", m["n"])
            else:
                print(src, v, m)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
