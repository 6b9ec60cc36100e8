"""How far the template is from synthetic subjects: `mitsuface evaluate` of the neutral
template (zero identity weights) against the truth of N seeds.

Writes JSON (default benchmarks/results/template_gap.json) with per-seed and median numbers
(face crop and per region, mm). Only the truth matters here, so captures are tiny.

    .venv/bin/python benchmarks/template_gap.py [--seeds 1-10] [--template makehuman]
"""
import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import machine, write_json  # noqa: E402

from mitsuface.evaluate import evaluate_cli  # noqa: E402
from mitsuface.synth import synthesize, write_mesh_files  # noqa: E402
from mitsuface.template import load_template  # noqa: E402


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="1-10")
    ap.add_argument("--template", default="makehuman")
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "template_gap.json"))
    a = ap.parse_args()
    lo, _, hi = a.seeds.partition("-")
    seeds = list(range(int(lo), int(hi or lo) + 1))
    t = load_template(a.template)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        write_mesh_files(t.mesh, Path(tmp))
        for s in seeds:
            out = synthesize(s, Path(tmp) / f"s{s}", template=t, views=("front",), size=64, spp=1,
                             progress=False)
            g = evaluate_cli(Path(tmp) / "mesh.ply", out / "truth")["geometry"]
            row = {"seed": s, "median_mm": g["median_mm"], "mean_mm": g["mean_mm"],
                   "p95_mm": g["p95_mm"],
                   "regions": {k: v["median_mm"] for k, v in g["regions"].items()}}
            rows.append(row)
            print(f"seed {s}: median {g['median_mm']:.3f} mm, p95 {g['p95_mm']:.3f} mm", flush=True)
    med = {k: float(np.median([r[k] for r in rows])) for k in ("median_mm", "mean_mm", "p95_mm")}
    med["regions"] = {k: float(np.median([r["regions"][k] for r in rows])) for k in rows[0]["regions"]}
    res = {"benchmark": "template_gap", "machine": machine(), "template": t.name,
           "protocol": "landmark (same-topology vertex ids) rigid alignment + ICP, NoW 95 mm crop",
           "per_seed": rows, "median_over_seeds": med}
    print(f"median over seeds: {med['median_mm']:.3f} mm; wrote {write_json(a.out, res)}")


if __name__ == "__main__":
    main()
