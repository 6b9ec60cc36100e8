"""Time `mitsuface synth --seed 1` (five views, 1024 px by default) and check determinism.

Warm-up: one small run (JIT compilation, template cache). Then ``--repeat`` timed runs of the
full-size capture; reports median and spread, peak memory, and whether every run wrote
byte-identical truth files. Writes JSON (default benchmarks/results/synth.json).

    .venv/bin/python benchmarks/synth.py [--size 1024] [--spp 96] [--repeat 3] [--out FILE]
"""
import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import machine, peak_rss_mib, write_json  # noqa: E402

from mitsuface.synth import DEFAULT_VIEWS, synthesize, truth_digest  # noqa: E402


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=1024)
    ap.add_argument("--spp", type=int, default=96)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "synth.json"))
    a = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        synthesize(a.seed, Path(tmp) / "warm", size=128, spp=4, progress=False)
        times, digests = [], []
        for k in range(a.repeat):
            t0 = time.perf_counter()
            out = synthesize(a.seed, Path(tmp) / f"run{k}", size=a.size, spp=a.spp, progress=False)
            times.append(time.perf_counter() - t0)
            digests.append(truth_digest(out))
            print(f"run {k}: {times[-1]:.1f} s", flush=True)
    res = {"benchmark": "synth", "machine": machine(), "seed": a.seed, "size": a.size,
           "spp": a.spp, "views": list(DEFAULT_VIEWS), "repeat": a.repeat,
           "seconds": {"median": float(np.median(times)), "min": float(min(times)),
                       "max": float(max(times)), "all": times},
           "peak_rss_mib": peak_rss_mib(),
           "truth_byte_identical": all(d == digests[0] for d in digests),
           "target_seconds": 180}
    print(f"median {res['seconds']['median']:.1f} s (min {min(times):.1f}, max {max(times):.1f}); "
          f"identical truth: {res['truth_byte_identical']}; wrote {write_json(a.out, res)}")


if __name__ == "__main__":
    main()
