"""Camera errors of finished `mitsuface refine` runs: the alignment's against the final ones.

    .venv/bin/python benchmarks/refined_cameras.py RUN [RUN ...] --out benchmarks/results/X.json

Each RUN is a refine run folder of a synthetic capture (``stages.json`` names the capture; its
``truth/`` is used). Per run and view, :func:`mitsuface.evaluate.evaluate_run`: the alignment's
pose errors (``RUN/align``; raw and relative to the fitted head) and the final refined cameras'
(``RUN/refine_k/cameras``; raw and relative to the refined head ``refine_k/mesh.ply``). The summary
gives, per view, the median over runs of rotation (deg), camera centre (mm) and translation (mm).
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


def run_row(run: Path) -> dict:
    from mitsuface.evaluate import evaluate_run
    cap = Path(json.loads((run / "stages.json").read_text())["capture"])
    r = evaluate_run(run, cap / "truth")
    row = {"run": str(run), "capture": str(cap), "align": {}, "refined": {},
           "refined_outer": r["refined"]["outer"]}
    for src, views in (("align", r["views"]), ("refined", r["refined"]["views"])):
        for v, rec in views.items():
            row[src][v] = {k: rec[k] for k in rec if k.split("_head")[0] in KEYS}
    return row


def summarize(rows) -> dict:
    out = {}
    for src in ("align", "refined"):
        views = sorted({v for r in rows for v in r[src]})
        out[src] = {}
        for v in views:
            recs = [r[src][v] for r in rows if v in r[src]]
            keys = [k for k in recs[0] if all(k in x for x in recs)]
            out[src][v] = {k: round(float(np.median([x[k] for x in recs])), 3) for k in keys}
            out[src][v]["n"] = len(recs)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("runs", nargs="+", type=Path, help="finished refine run folders")
    ap.add_argument("--out", type=Path, required=True, help="JSON to write")
    ap.add_argument("--note", default="", help="free text stored with the result")
    a = ap.parse_args(argv)
    rows = [run_row(r) for r in a.runs]
    res = {"benchmark": "refined_cameras", "note": a.note, "runs": rows, "median": summarize(rows)}
    a.out.parent.mkdir(parents=True, exist_ok=True)
    tmp = a.out.with_suffix(".tmp")
    tmp.write_text(json.dumps(res, indent=1))
    tmp.replace(a.out)
    for src, views in res["median"].items():
        for v, m in views.items():
            print(src, v, {k: m[k] for k in m if k != "n"}, "n =", m["n"])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
