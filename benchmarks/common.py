"""Shared helpers for benchmark scripts: machine facts and JSON output."""
import json
import os
import platform
import resource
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
