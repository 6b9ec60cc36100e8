"""Finished `mitsuface refine` runs measured under both scan-to-mesh protocols.

    .venv/bin/python benchmarks/refine_visible.py --seeds 100-109 \\
        --variant 'full=runs/bench/refine/s24rb1/full/seed{seed:04d}' \\
        --variant 'no_sem=runs/bench/refine/s25nosem/no_sem/seed{seed:04d}' \\
        --out benchmarks/results/refine_visible_s29.json

For every run folder (``{seed}`` pattern per variant; runs of ``benchmarks/refine.py``, which
writes ``landmark_fitted_start.ply`` beside them) the landmark-fitted start (``"start"``, without
the dual camera's metric scale), the run's own start mesh v⁰ (``"v0"``, ``start/mesh.ply``: that
head at its metric size) and the last refined mesh (``refine_k/mesh.ply``, the highest finished
k) are evaluated with
``mitsuface.evaluate.evaluate_cli`` against ``runs/bench/refine_captures/seedNNNN_<size>/truth``:
``"all"`` = the all-vertex face crop (``geometry``), ``"visible"`` = only the truth vertices a
truth camera sees (``geometry_visible``, :func:`mitsuface.evaluate.visible_vertices`). Per
variant: median over subjects of the change from each start, the smallest change, and the
regions whose median did not fall. Nothing is re-run: the meshes are the runs' own; a mesh
already measured in ``--out`` (same path and modification time) is read back from it.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def last_mesh(run: Path) -> Path:
    """The mesh of the highest finished ``refine_k`` of ``run``."""
    ks = sorted(int(p.name.split("_")[1]) for p in run.glob("refine_*")
                if p.name.split("_")[1].isdigit() and (p / "mesh.ply").is_file())
    if not ks:
        raise SystemExit(f"{run}: no finished refine_k/mesh.ply")
    return run / f"refine_{ks[-1]}" / "mesh.ply"


_DONE: dict = {}


def protocols(mesh: Path, truth: Path) -> dict:
    from mitsuface.evaluate import evaluate_cli
    key = (str(mesh), mesh.stat().st_mtime_ns)
    if key in _DONE:
        return _DONE[key]
    from benchmarks.refine import _geometry_summary
    res = evaluate_cli(mesh, truth)
    out = {name: _geometry_summary(res[field])
           for name, field in (("all", "geometry"), ("visible", "geometry_visible"))}
    out["visible_fraction_of_crop"] = res["geometry_visible"]["visible_fraction_of_crop"]
    out["mtime_ns"] = key[1]
    _DONE[key] = out
    return out


def summary(recs: list) -> dict:
    out = {}
    for start in ("start", "v0"):
        for name in ("all", "visible"):
            ch = [r[f"change_pct_from_{start}"][name] for r in recs]
            worse = sorted(f"{k} (seed {r['seed']})" for r in recs
                           for k, a in r["final"][name]["regions_median_mm"].items()
                           if a >= r[start][name]["regions_median_mm"].get(k, -np.inf))
            out[f"{name}_from_{start}"] = {
                "subjects": len(recs),
                "start_median_mm": round(float(np.median([r[start][name]["median_mm"] for r in recs])), 4),
                "final_median_mm": round(float(np.median([r["final"][name]["median_mm"] for r in recs])), 4),
                "change_pct_median": round(float(np.median(ch)), 1),
                "change_pct_worst": round(float(max(ch)), 1),
                "subjects_below_minus_40pct": int(sum(c <= -40.0 for c in ch)),
                "regions_not_below_start": worse}
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", required=True, help="e.g. 100-109 or 101,104")
    ap.add_argument("--variant", action="append", required=True,
                    help="NAME=PATTERN of the run folders, {seed} formatted (repeatable)")
    ap.add_argument("--size", type=int, default=1024, help="capture size of the truth folders")
    ap.add_argument("--out", required=True)
    a = ap.parse_args()
    from benchmarks.common import machine, write_json
    from mitsuface.cli import _parse_seeds
    seeds = _parse_seeds(a.seeds)
    if Path(a.out).is_file():   # meshes measured before (same path and modification time)
        for v in json.loads(Path(a.out).read_text()).get("variants", {}).values():
            for r in v.get("runs", []):
                for k, f in (("start", "landmark_fitted_start.ply"), ("v0", "start/mesh.ply"),
                             ("final", r.get("final_mesh"))):
                    if k in r and "mtime_ns" in r[k] and f:
                        p = REPO / (r["final_mesh"] if k == "final" else f"{r['run']}/{f}")
                        _DONE[(str(p), r[k]["mtime_ns"])] = r[k]
    result = {"benchmark": "refine_visible", "machine": machine(), "seeds": seeds, "variants": {}}
    for spec in a.variant:
        name, _, pattern = spec.partition("=")
        if not pattern:
            raise SystemExit(f"--variant {spec!r}: expected NAME=PATTERN")
        recs = []
        for seed in seeds:
            run = REPO / pattern.format(seed=seed)
            if not run.is_dir():
                print(f"{name} seed {seed}: {run} missing, skipped", flush=True)
                continue
            truth = REPO / "runs" / "bench" / "refine_captures" / f"seed{seed:04d}_{a.size}" / "truth"
            start, final = run / "landmark_fitted_start.ply", last_mesh(run)
            if not start.is_file():
                raise SystemExit(f"{start}: missing (written by benchmarks/refine.py)")
            rec = {"seed": seed, "run": str(run.relative_to(REPO)),
                   "final_mesh": str(final.relative_to(REPO)),
                   "start": protocols(start, truth), "v0": protocols(run / "start" / "mesh.ply", truth),
                   "final": protocols(final, truth)}
            for s0 in ("start", "v0"):
                rec[f"change_pct_from_{s0}"] = {k: round(100.0 * (rec["final"][k]["median_mm"]
                                                                  / rec[s0][k]["median_mm"] - 1.0), 1)
                                                for k in ("all", "visible")}
            recs.append(rec)
            print(f"{name} seed {seed}: all {rec['start']['all']['median_mm']} (v0 "
                  f"{rec['v0']['all']['median_mm']}) -> {rec['final']['all']['median_mm']} mm, visible "
                  f"{rec['start']['visible']['median_mm']} (v0 {rec['v0']['visible']['median_mm']}) -> "
                  f"{rec['final']['visible']['median_mm']} mm; change {rec['change_pct_from_start']} "
                  f"(from v0 {rec['change_pct_from_v0']}) %", flush=True)
        result["variants"][name] = {"pattern": pattern, "runs": recs,
                                    "summary": summary(recs) if recs else None}
        write_json(a.out, result)
    print(json.dumps({k: v["summary"] for k, v in result["variants"].items()}, indent=1))


if __name__ == "__main__":
    main()
