"""resolve_intersections on existing refine runs: new self-intersecting pairs, flipped triangles
and face-crop scan-to-mesh error against the truth, before and after the repair.

For each run folder (default RUNS: the sem_diag study runs — truth cameras + truth
segmentation, and runs without the 90° views — and the scenes/refine.toml "full" runs at 256 px,
which also have flipped triangles) the final outer iteration's mesh (``refine_K/vertices.npy``, K the largest) is repaired
against ``start/`` (v⁰ and its saved self-intersecting pairs) with
:func:`mitsuface.resolve_intersections.resolve_intersections` (default settings). Counts come
from :func:`mitsuface.mesh_validity.validity_report`; errors from
:func:`mitsuface.evaluate.evaluate_cli` (= ``mitsuface evaluate``: landmark + ICP alignment,
face crop 95 mm, per region) against ``<capture>/truth`` (capture from the run's log.json), the
meshes written as PLY by the same writer as refine_run. Also the diagnosis: new pairs by part
pair (detached shells named by their template region) before and after.

``python benchmarks/resolve_intersections.py [RUN ...]`` → benchmarks/results/resolve_intersections.json
"""
from __future__ import annotations

import collections
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
OUT = REPO / "benchmarks" / "results" / "resolve_intersections.json"
SEM = REPO / "runs" / "bench" / "refine" / "sem_diag"
RUNS = [SEM / "truth_cams_truth_seg" / "seed0021", SEM / "truth_cams_truth_seg" / "seed0022",
        SEM / "truth_cams_no90" / "seed0021", SEM / "aligned_truth_seg_no90" / "seed0022",
        SEM / "aligned_no90" / "seed0021",
        REPO / "runs" / "bench" / "refine" / "s256_r192_o2_i8" / "full" / "seed0021",
        REPO / "runs" / "bench" / "refine" / "s256_r192_o2_i8" / "full" / "seed0022"]


def part_labels(t):
    """(F,) str label per face: 'skin-region' on the main surface, the region of a shell + '#c'."""
    from mitsuface.resolve_intersections import _components
    comp = _components(t.mesh.faces, t.mesh.n_vertices)
    lab = np.empty(len(comp), object)
    for i, (c, r) in enumerate(zip(comp, t.region)):
        lab[i] = (f"main:{t.region_names[r]}" if c == 0 else f"shell{c}:{t.region_names[r]}")
    return lab


def by_part(pairs, lab) -> dict:
    c = collections.Counter(" / ".join(sorted((lab[a], lab[b]))) for a, b in pairs)
    return dict(c.most_common())


def new_pairs(mesh, p0):
    from mitsuface.mesh_validity import self_intersecting_pairs
    old = {tuple(p) for p in p0.tolist()}
    return [p for p in self_intersecting_pairs(mesh).tolist() if tuple(p) not in old]


def error(mesh, truth: Path) -> dict:
    from mitsuface.evaluate import evaluate_cli
    from mitsuface.synth import write_mesh_files
    with tempfile.TemporaryDirectory() as d:
        write_mesh_files(mesh, Path(d), "mesh")
        g = evaluate_cli(Path(d) / "mesh.ply", truth)["geometry"]
    return {"median_mm": round(g["median_mm"], 4), "mean_mm": round(g["mean_mm"], 4),
            "p95_mm": round(g["p95_mm"], 4),
            "regions_median_mm": {k: round(v["median_mm"], 4) for k, v in g["regions"].items()
                                  if v.get("n")}}


def run_one(run: Path, t, lab) -> dict:
    from mitsuface.mesh_validity import validity_report
    from mitsuface.resolve_intersections import resolve_intersections
    log = json.loads((run / "log.json").read_text())
    truth = Path(log["capture"]) / "truth"
    ks = sorted(int(p.name.split("_")[1]) for p in run.glob("refine_*") if (p / "vertices.npy").is_file())
    k = ks[-1]
    start = t.mesh.with_vertices(np.load(run / "start" / "vertices.npy"))
    p0 = np.load(run / "start" / "self_intersecting_pairs.npy")
    mesh = t.mesh.with_vertices(np.load(run / f"refine_{k}" / "vertices.npy"))
    t0 = time.perf_counter()
    fixed, info = resolve_intersections(mesh, start, t, p0)
    sec = time.perf_counter() - t0
    before, after = validity_report(mesh, start, p0), validity_report(fixed, start, p0)
    d = np.linalg.norm(fixed.vertices.astype(np.float64) - mesh.vertices, axis=1) * 1e3
    return {"run": str(run.relative_to(REPO)), "mesh": f"refine_{k}", "truth": str(truth.relative_to(REPO))
            if truth.is_relative_to(REPO) else str(truth),
            "validity_before": before, "validity_after": after,
            "new_pairs_by_part_before": by_part(new_pairs(mesh, p0), lab),
            "new_pairs_by_part_after": by_part(new_pairs(fixed, p0), lab),
            "error_start": error(start, truth), "error_before": error(mesh, truth),
            "error_after": error(fixed, truth),
            "moved_vertices": int((d > 0).sum()), "vertex_move_mm_max": round(float(d.max()), 4),
            "seconds": round(sec, 3), "info": info}


def main(argv=None):
    from mitsuface.template import load_template
    runs = [Path(a).resolve() for a in (argv if argv else [])] or RUNS
    t = load_template("makehuman")
    lab = part_labels(t)
    rows = []
    for run in runs:
        if not (run / "log.json").is_file():
            print(f"skip {run}: no log.json", file=sys.stderr)
            continue
        r = run_one(run, t, lab)
        rows.append(r)
        print(r["run"], r["validity_before"]["new_self_intersecting_pairs"], "->",
              r["validity_after"]["new_self_intersecting_pairs"], "new pairs; flips",
              r["validity_before"]["flipped_triangles"], "->", r["validity_after"]["flipped_triangles"],
              "; median", r["error_before"]["median_mm"], "->", r["error_after"]["median_mm"], "mm;",
              r["seconds"], "s", flush=True)
    out = {"what": "resolve_intersections (default settings) on the final mesh of existing refine "
                   "runs; error = evaluate_cli face crop vs the capture's truth",
           "settings": "resolve_intersections defaults (blend_radius 3 mm, skin_blend 2 mm, "
                       "mouth_anchor 'self', repair_flips True, max_iters 30)",
           "host": platform.node(), "cpu_count": os.cpu_count(),
           "loadavg_at_end": [round(x, 2) for x in os.getloadavg()],
           "timing_note": "seconds measured under load (2 shared cores, other agents running; "
                          "see loadavg_at_end)",
           "parts": {"shell1": "eye_left", "shell2": "eye_right", "shell3": "upper teeth",
                     "shell4": "lower teeth", "shell5": "tongue",
                     "main:mouth_interior": "mouth bag (attached to the lips)"},
           "runs": rows}
    OUT.parent.mkdir(parents=True, exist_ok=True)
    OUT.write_text(json.dumps(out, indent=1) + "\n")
    print("wrote", OUT)


if __name__ == "__main__":
    main(sys.argv[1:])
