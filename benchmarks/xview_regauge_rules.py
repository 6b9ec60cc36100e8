"""Diagnosis: which re-gauge rule puts the bundle's cameras closest to the truth ([run] xview_regauge).

    .venv/bin/python benchmarks/xview_regauge_diag.py --seeds 21-25,37-51 \\
        --keep runs/bench/regauge_keep --out benchmarks/results/xview_regauge_diag20.json
    .venv/bin/python benchmarks/xview_regauge_rules.py --keep runs/bench/regauge_keep \\
        --out benchmarks/results/xview_regauge_rules.json

Reads the cameras ``xview_regauge_diag.py --keep`` stored per subject (the bundle stage with the
similarity and with translation only) and derives the camera *rotation* error of the rules in
between, without running the bundle again: translation only keeps the bundle's rotations R_b;
the similarity turns them by one rotation ω (R_b Rot(ω), recovered from the two stored sets); a
fraction α of the similarity's rotation gives R_b Rot(α ω), and "auto" takes α = 1 where
|ω| ≤ AUTO_REGAUGE_DEG, else α = 0. Rotation errors (deg, geodesic) against the truth cameras in
the truth head frame (``evaluate.head_gauge`` of the subject's alignment), front / left45 /
right45. Translations are not derived (they are re-fitted under each rotation). Reads truth for
the comparison only.
"""
import argparse
import json
import sys
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
VIEWS = ("front", "left45", "right45")
ALPHAS = (0.0, 0.25, 0.5, 0.75, 1.0)


def _load(seed_dir: Path, align: Path, truth: Path) -> dict:
    from mitsuface.camera import Camera
    from mitsuface.evaluate import head_gauge
    g = head_gauge(align, truth)
    tv = json.loads((truth / "views.json").read_text())

    def cam(mode, v):
        return Camera.from_json((seed_dir / mode / "poses" / f"{v}.json").read_text())
    omega = np.mean([Rotation.from_matrix(cam("translation", v).R.T @ cam("similarity", v).R).as_rotvec()
                     for v in VIEWS], 0)
    return {"omega": omega, "Rb": {v: cam("translation", v).R for v in VIEWS},
            "Rg": np.asarray(g["R"]), "Rt": {v: Camera.from_json(tv[v]["camera"]).R for v in VIEWS}}


def errors(rec: dict, alpha: float) -> list:
    """Rotation error (deg) per view of R_b Rot(α ω) in the truth head frame."""
    out = []
    for v in VIEWS:
        R = rec["Rb"][v] @ Rotation.from_rotvec(alpha * rec["omega"]).as_matrix() @ rec["Rg"].T
        out.append(float(np.degrees(Rotation.from_matrix(rec["Rt"][v].T @ R).magnitude())))
    return out


def main():
    from mitsuface.xview_bundle import AUTO_REGAUGE_DEG
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--keep", default="runs/bench/regauge_keep")
    ap.add_argument("--capture", default="runs/bench/refine_captures/seed{seed:04d}_1024")
    ap.add_argument("--align", default="runs/bench/align1024/seed{seed:04d}")
    ap.add_argument("--seeds", default=None, help="only these seeds (default: every stored one)")
    ap.add_argument("--out", required=True)
    a = ap.parse_args()
    from mitsuface.cli import _parse_seeds
    only = set(_parse_seeds(a.seeds)) if a.seeds else None
    recs = {}
    for d in sorted(Path(a.keep).glob("seed*")):
        if only is not None and int(d.name[4:]) not in only:
            continue
        if all((d / m / "poses" / "front.json").is_file() for m in ("similarity", "translation")):
            s = int(d.name[4:])
            recs[s] = _load(d, REPO / a.align.format(seed=s), REPO / a.capture.format(seed=s) / "truth")
    if not recs:
        raise SystemExit(f"{a.keep}: no stored bundle cameras (run xview_regauge_diag.py --keep first)")
    rules = {f"alpha_{al:g}": (lambda al: lambda r: al)(al) for al in ALPHAS}
    rules["auto"] = lambda r: 0.0 if np.degrees(np.linalg.norm(r["omega"])) > AUTO_REGAUGE_DEG else 1.0
    per = {str(s): {"similarity_rotation_deg": round(float(np.degrees(np.linalg.norm(r["omega"]))), 3),
                    **{k: [round(e, 3) for e in errors(r, f(r))] for k, f in rules.items()}}
           for s, r in recs.items()}
    summary = {k: {"median_deg": [round(float(x), 3) for x in np.median([per[s][k] for s in per], 0)],
                   "mean_deg": round(float(np.mean([per[s][k] for s in per])), 3),
                   "max_deg": round(float(np.max([per[s][k] for s in per])), 3)} for k in rules}
    out = {"note": __doc__.split("\n\n")[2].replace("\n", " "), "views": list(VIEWS),
           "auto_limit_deg": AUTO_REGAUGE_DEG, "seeds": list(per), "summary": summary, "per_seed": per}
    Path(a.out).write_text(json.dumps(out, indent=1))
    for k, v in summary.items():
        print(f"{k:10s} median {v['median_deg']}  mean {v['mean_deg']:.3f}  max {v['max_deg']:.3f}")


if __name__ == "__main__":
    main()
