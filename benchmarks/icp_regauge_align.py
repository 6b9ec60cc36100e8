"""Redo an alignment's front/±45° bundle with another re-gauge (session 21, [run] xview_regauge).

    .venv/bin/python benchmarks/icp_regauge_align.py SEED [MODE]     # MODE: icp_average (default), icp, robust

Copies ``runs/bench/align1024/seed{S}`` (a finished ``mitsuface align`` run of the 1024-px
capture ``runs/bench/refine_captures/seed{S}_1024``) to ``runs/bench/s21/align_{MODE}/seed{S}``,
puts its landmark poses (``poses_landmarks/``) back in ``poses/`` and runs
``pipeline.bundle_aligned`` with ``ALIGN_BUNDLE["xview_regauge"] = MODE`` and no profiles (the
refinement preset uses front / ±45° only). ``benchmarks/refine.py --align-pattern`` then refines
from it (``--set-run 'xview_regauge="MODE"'`` so that the run reuses this bundle);
``benchmarks/icp_regauge_cameras.py`` compares its cameras with the truth.
"""
import json
import shutil
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def main():
    import mitsuface.pipeline as P
    from mitsuface.template import load_template
    seed = int(sys.argv[1])
    mode = sys.argv[2] if len(sys.argv) > 2 else "icp_average"
    src = REPO / f"runs/bench/align1024/seed{seed:04d}"
    dst = REPO / f"runs/bench/s21/align_{mode}/seed{seed:04d}"
    cap = REPO / f"runs/bench/refine_captures/seed{seed:04d}_1024/capture"
    while not (src / "summary.json").is_file():   # the alignment may still be running
        time.sleep(20)
    if (dst / "bundle.json").is_file():
        return
    shutil.rmtree(dst, ignore_errors=True)
    shutil.copytree(src, dst)
    (dst / "bundle.json").unlink()
    for f in (dst / "poses_landmarks").glob("*.json"):
        shutil.copyfile(f, dst / "poses" / f.name)
    shutil.rmtree(dst / "poses_three_view", ignore_errors=True)
    P.ALIGN_BUNDLE = {**P.ALIGN_BUNDLE, "xview_regauge": mode}
    views = [v for v in ("front", "left45", "right45", "left90", "right90") if (dst / "poses" / f"{v}.json").is_file()]
    info = P.bundle_aligned(dst, cap, load_template("makehuman"), views, progress=False, profile_gate_deg=None)
    print(seed, json.dumps(info.get("regauge")), info.get("rounds"))


if __name__ == "__main__":
    main()
