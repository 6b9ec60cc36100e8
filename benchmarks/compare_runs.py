"""Compare two run folders file by file: where does a rerun (another machine, another JIT target,
another code version) first differ?

    .venv/bin/python benchmarks/compare_runs.py RUN_A RUN_B [--json OUT]

Per file present in RUN_A: identical bytes are skipped; JSON files report how many numbers
differ and the largest |difference| (keys with "second" or "time" in their path are ignored:
wall times always differ); PNG/EXR images the number and share of differing pixels; other files
"bytes differ". Files missing in RUN_B are listed. Session 32 used it to show that two
`mitsuface align` runs on one machine differ only in their timings, and that with
``MITSUFACE_JIT_TARGET=x86-64-v3`` the landmarks, the identity fit and the poses before the bundle
(``poses_landmarks/``) agree while the cameras differ from the bundle on (README, "Results that
depend on the machine").
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def _flat(x, pre=""):
    if isinstance(x, dict):
        for k, v in x.items():
            yield from _flat(v, f"{pre}.{k}")
    elif isinstance(x, list):
        for i, v in enumerate(x):
            yield from _flat(v, f"{pre}[{i}]")
    else:
        yield pre, x


def _timing(key: str) -> bool:
    return "second" in key or "time" in key


def compare_json(fa: Path, fb: Path) -> dict:
    da, db = dict(_flat(json.loads(fa.read_text()))), dict(_flat(json.loads(fb.read_text())))
    worst, where, n = 0.0, None, 0
    for k in sorted(set(da) | set(db)):
        if _timing(k):
            continue
        va, vb = da.get(k), db.get(k)
        num = all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in (va, vb))
        if num and va != vb:
            n += 1
            if abs(va - vb) > worst:
                worst, where = abs(va - vb), k
        elif not num and va != vb:
            n += 1
    return {"values_differ": n, "max_abs_diff": worst, "at": where}


def compare_image(fa: Path, fb: Path) -> dict:
    import cv2
    ia, ib = cv2.imread(str(fa), cv2.IMREAD_UNCHANGED), cv2.imread(str(fb), cv2.IMREAD_UNCHANGED)
    if ia is None or ib is None or ia.shape != ib.shape:
        return {"image": "unreadable or other shape"}
    d = (ia != ib).reshape(ia.shape[0], ia.shape[1], -1).any(-1)
    return {"pixels_differ": int(d.sum()), "share": round(float(d.mean()), 5)}


def compare_runs(a: Path, b: Path) -> dict:
    """{relative path: what differs} for every file of ``a`` that is not byte-identical in ``b``."""
    out = {}
    for fa in sorted(p for p in a.rglob("*") if p.is_file()):
        rel, fb = fa.relative_to(a), b / fa.relative_to(a)
        if not fb.is_file():
            out[str(rel)] = {"missing_in_b": True}
        elif fa.read_bytes() != fb.read_bytes():
            if fa.suffix == ".json":
                r = compare_json(fa, fb)
                if r["values_differ"]:
                    out[str(rel)] = r
            elif fa.suffix.lower() in (".png", ".exr"):
                out[str(rel)] = compare_image(fa, fb)
            else:
                out[str(rel)] = {"bytes_differ": True}
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run_a")
    ap.add_argument("run_b")
    ap.add_argument("--json", default=None, help="write the comparison here too")
    a = ap.parse_args(argv)
    ra, rb = Path(a.run_a), Path(a.run_b)
    for r in (ra, rb):
        if not r.is_dir():
            print(f"compare_runs: '{r}' is not a folder", file=sys.stderr)
            return 2
    res = compare_runs(ra, rb)
    for k, v in res.items():
        print(f"{k}: {v}")
    print(f"{len(res)} file(s) differ" if res else "identical apart from timings")
    if a.json:
        sys.path.insert(0, str(Path(__file__).resolve().parent))
        from common import machine
        Path(a.json).write_text(json.dumps({"a": str(ra), "b": str(rb), "machine": machine(),
                                            "files": res}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
