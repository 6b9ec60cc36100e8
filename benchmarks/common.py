"""Shared helpers for benchmark scripts: machine facts and JSON output."""
import json
import os
import platform
import resource
import sys
import time
from pathlib import Path


def machine() -> dict:
    import drjit
    import mitsuba
    from mitsuface.backend import VARIANT
    return {"cpu_count": os.cpu_count(), "platform": platform.platform(),
            "python": platform.python_version(), "mitsuba": mitsuba.__version__,
            "drjit": drjit.__version__, "variant": VARIANT,
            "libllvm": os.environ.get("DRJIT_LIBLLVM_PATH"),
            "cpu_model": cpu_model(), "jit_target": jit_target(),
            "date": time.strftime("%Y-%m-%d %H:%M:%S")}


def cpu_model() -> str | None:
    """The CPU's model name from /proc/cpuinfo (None elsewhere): results can differ by machine."""
    from mitsuface.backend import cpu_info
    return cpu_info("model name")


def jit_target() -> dict:
    """Dr.Jit's LLVM code-generation target ({"cpu", "vector_width", "env"}): kernels compiled
    for another target give results that differ in the last bits (README)."""
    from mitsuface.backend import jit_target as jt
    return dict(jt(), env=os.environ.get("MITSUFACE_JIT_TARGET"))


def peak_rss_mib() -> float:
    """Peak resident memory of this process and its finished children, MiB."""
    self_kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    child_kb = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    return max(self_kb, child_kb) / 1024.0


def write_json(path, obj) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(obj, indent=2) + "\n")
    os.replace(tmp, path)
    return path


def runs_cli(doc: str, benchmark: str, diagnose, **extra) -> dict:
    """The command line of a diagnostic over finished run folders: ``RUN... --out JSON``;
    ``{"benchmark": benchmark, **extra, "runs": [diagnose(run) for run in RUN...]}`` is written
    to JSON (atomically) and returned. doc: the script's docstring (its first paragraph is the
    ``--help`` description)."""
    import argparse
    ap = argparse.ArgumentParser(description=doc.split("\n\n")[0])
    ap.add_argument("runs", nargs="+", type=Path, help="finished `mitsuface refine` run folders")
    ap.add_argument("--out", type=Path, required=True, help="the results JSON")
    a = ap.parse_args()
    res = {"benchmark": benchmark, **extra, "runs": [diagnose(r) for r in a.runs]}
    write_json(a.out, res)
    return res


def seeds_cli(doc: str, benchmark: str, diagnose, show=None, argv=None) -> int:
    """The command line of a diagnostic over finished runs of synthetic seeds: ``--seeds S
    --runs PATTERN [--captures PATTERN] --out JSON`` (patterns with ``{seed}``). For each seed,
    ``diagnose(seed, run, capture)`` (the capture folder holds ``truth/``) → that seed's entry of
    ``{"benchmark", "machine", "seeds": {seed: entry}}``, written (atomically) after every seed;
    ``show(entry)`` is printed per seed (default: the whole entry). A missing run or truth
    folder: a one-line error and 2."""
    import argparse
    from mitsuface.cli import _parse_seeds
    ap = argparse.ArgumentParser(description=doc.split("\n\n")[0])
    ap.add_argument("--seeds", required=True, help="e.g. 121-124 or 121,123")
    ap.add_argument("--runs", required=True, help="run folder pattern with {seed}")
    ap.add_argument("--captures", default="runs/bench/refine_captures/seed{seed:04d}_1024",
                    help="capture folder pattern with {seed} (its truth/ is used)")
    ap.add_argument("--out", required=True, help="JSON to write")
    a = ap.parse_args(argv)
    res = {"benchmark": benchmark, "machine": machine(), "seeds": {}}
    for seed in _parse_seeds(a.seeds):
        run, cap = Path(a.runs.format(seed=seed)), Path(a.captures.format(seed=seed))
        for p in (run, cap / "truth"):
            if not p.is_dir():
                print(f"{p}: not found", file=sys.stderr)
                return 2
        res["seeds"][str(seed)] = entry = diagnose(seed, run, cap)
        print(seed, json.dumps(entry if show is None else show(entry)), flush=True)
        write_json(a.out, res)
    return 0
