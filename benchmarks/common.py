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
            "date": time.strftime("%Y-%m-%d %H:%M:%S")}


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
