"""Cameras of an alignment and of its re-bundled copy against the truth (session 21).

    .venv/bin/python benchmarks/icp_regauge_cameras.py MODE SEED...

For each seed: the front / ±45° poses of ``runs/bench/align1024/seed{S}`` ("aligned") and of
``runs/bench/s21/align_{MODE}/seed{S}`` (``benchmarks/icp_regauge_align.py``) relative to the
fitted head, under the evaluation's gauge (``evaluate.head_gauge``: Umeyama of the face crop's
vertices) and under the ICP gauge of the fitted head onto the truth face crop (keys
``*_icp_gauge``; ``benchmarks/xview_icp_gauge_diag.py errors``). Writes
``runs/bench/s21/camev_{MODE}_{S}.json``. Reads truth for the comparison only.
"""
import json
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "benchmarks"))
V = ("front", "left45", "right45")


def main():
    from mitsuface.camera import Camera
    from mitsuface.evaluate import head_gauge
    from mitsuface.project_photons import fitted_head
    from mitsuface.template import load_template
    from xview_icp_gauge_diag import errors, truth_icp_gauge
    t = load_template("makehuman")
    mode = sys.argv[1]
    for seed in map(int, sys.argv[2:]):
        cap = REPO / f"runs/bench/refine_captures/seed{seed:04d}_1024/truth"
        al = REPO / f"runs/bench/align1024/seed{seed:04d}"
        alt = REPO / f"runs/bench/s21/align_{mode}/seed{seed:04d}"
        vj = json.loads((cap / "views.json").read_text())
        truth = {v: Camera.from_json(vj[v]["camera"]) for v in V}
        g = head_gauge(al, cap)
        mesh = fitted_head(al, t)
        gicp = truth_icp_gauge(mesh, cap, g)
        out = {}
        for name, d in (("aligned", al), (mode, alt)):
            cams = {v: Camera.from_json((d / "poses" / f"{v}.json").read_text()) for v in V}
            e = errors(cams, truth, g, gicp)
            out[name] = e
            print(seed, name, "rotation", [e[v]["rotation_error_deg"] for v in V],
                  "centre", [e[v]["position_error_mm"] for v in V],
                  "| icp gauge rotation", [e[v]["rotation_error_deg_icp_gauge"] for v in V], flush=True)
        (REPO / f"runs/bench/s21/camev_{mode}_{seed}.json").write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
