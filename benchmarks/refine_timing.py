"""Wall time and peak memory of one whole `mitsuface refine` (its own alignment included).

    .venv/bin/python benchmarks/refine_timing.py CAPTURE --config scenes/refine_xview.toml \\
        --outer 3 --repeats 2 --out runs/bench/timing.json

Issue 6's budget: five views at 512 px, 3 outer iterations, ≤ 15 minutes and ≤ 6 GiB on the
2-core machine. Each repeat runs ``mitsuface refine CAPTURE --out RUN --config C --outer N`` in a
fresh process under ``/usr/bin/time -v`` (a new run folder each time: nothing is reused), and
records the wall time, the peak resident memory, the CPU share, each stage's seconds
(``RUN/log.json``), the alignment's own steps (``RUN/align/summary.json`` ``step_seconds``), the
load average before and after, and the face-crop scan-to-mesh error of the start and the final
mesh against ``CAPTURE/truth``. The summary gives the median over the repeats (one repeat: that
run). A run on a machine with other work is marked ``under_load`` (1-minute load above 0.5 at its
start): time it again when the machine is idle.
"""
from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO / "benchmarks"))
from common import machine, write_json  # noqa: E402


def time_v(stderr: str) -> dict:
    """The fields of ``/usr/bin/time -v`` this benchmark keeps."""
    keys = {"elapsed": r"Elapsed \(wall clock\) time.*: (\S+)",
            "max_rss_kb": r"Maximum resident set size \(kbytes\): (\d+)",
            "cpu_percent": r"Percent of CPU this job got: (\S+)"}
    out = {}
    for k, pat in keys.items():
        m = re.search(pat, stderr)
        if m:
            out[k] = int(m.group(1)) if k == "max_rss_kb" else m.group(1)
    return out


def error_mm(mesh: Path, truth: Path) -> dict:
    """Face-crop scan-to-mesh median / mean / p95 (mm) and the region medians
    (:func:`mitsuface.evaluate.evaluate_cli`, as ``mitsuface evaluate --pred --truth``)."""
    from mitsuface.evaluate import evaluate_cli
    g = evaluate_cli(mesh, truth)["geometry"]
    return {"median": round(g["median_mm"], 4), "mean": round(g["mean_mm"], 4),
            "p95": round(g["p95_mm"], 4),
            "regions_median": {k: round(v["median_mm"], 4) for k, v in g["regions"].items()
                               if v.get("n")}}


def one_run(capture: Path, run: Path, config: Path, outer: int) -> dict:
    if run.exists():
        shutil.rmtree(run)
    cmd = ["/usr/bin/time", "-v", sys.executable, "-m", "mitsuface", "refine", str(capture),
           "--out", str(run), "--config", str(config), "--outer", str(outer)]
    load0 = os.getloadavg()
    t0 = time.perf_counter()
    p = subprocess.run(cmd, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if p.returncode != 0:
        tail = p.stderr.strip().splitlines()[-1] if p.stderr.strip() else f"rc {p.returncode}"
        raise SystemExit(f"refine_timing: '{run}': mitsuface refine failed: {tail}")
    log = json.loads((run / "log.json").read_text())
    align = json.loads((run / "align" / "summary.json").read_text())
    truth = capture / "truth"
    final = log["outer"][-1]["mesh"]
    rec = {"run": str(run), "wall_s": round(wall, 1), "time_v": time_v(p.stderr),
           "stage_seconds": log["stage_seconds"], "align_step_seconds": align.get("step_seconds"),
           "seconds_total": log["seconds_total"], "s_per_iter_median": log["s_per_iter_median"],
           "peak_rss_mib": log["peak_rss_mib"], "validity": log["validity"],
           "loadavg_before": [round(x, 2) for x in load0],
           "loadavg_after": [round(x, 2) for x in os.getloadavg()]}
    rec["without_align_s"] = round(rec["seconds_total"] - rec["stage_seconds"].get("align", 0.0), 1)
    rec["under_load"] = load0[0] > 0.5
    if truth.is_dir():
        rec["error_mm"] = {"start": error_mm(run / "start" / "mesh.ply", truth),
                           "final": error_mm(run / final, truth), "final_mesh": final}
    return rec


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("capture", type=Path, help="a synthetic subject folder (mitsuface synth)")
    ap.add_argument("--config", type=Path, default=REPO / "scenes" / "refine_xview.toml")
    ap.add_argument("--outer", type=int, default=3)
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--runs", type=Path, default=REPO / "runs" / "bench" / "refine_timing",
                    help="parent of the run folders (each repeat gets a new one)")
    ap.add_argument("--out", type=Path, required=True, help="the results JSON")
    a = ap.parse_args()
    if not (a.capture / "truth").is_dir():
        ap.error(f"'{a.capture}': no truth/ folder (a synthetic subject?)")
    if not a.config.is_file():
        ap.error(f"--config '{a.config}': not found")
    import mitsuface  # noqa: F401  (its environment settings, as the CLI has them)
    res = {"benchmark": "refine_timing", "capture": str(a.capture), "config": str(a.config),
           "outer": a.outer, "machine": machine(), "runs": []}
    stamp = time.strftime("%Y%m%d_%H%M%S")
    for i in range(a.repeats):
        res["runs"].append(one_run(a.capture, a.runs / f"{a.capture.name}_{stamp}_{i}",
                                   a.config, a.outer))
        walls = [r["wall_s"] for r in res["runs"]]
        res["summary"] = {"repeats": len(walls), "wall_s_median": round(statistics.median(walls), 1),
                          "wall_min_median": round(statistics.median(walls) / 60, 2),
                          "peak_rss_gib_max": round(max(r["time_v"].get("max_rss_kb", 0)
                                                        for r in res["runs"]) / 2 ** 20, 2),
                          "any_under_load": any(r["under_load"] for r in res["runs"])}
        write_json(a.out, res)
        print(f"refine_timing: run {i + 1}/{a.repeats}: {walls[-1] / 60:.1f} min", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
