"""Metric scale from the dual camera (mitsuface.metric_scale) over synthetic subjects.

    .venv/bin/python benchmarks/metric_scale.py --seeds 1-10 \\
        --align 'runs/align_bench3/align{seed:04d}-dense' \\
        --capture 'runs/bench/segment_captures/seed{seed:04d}_512_16' --spp 16

For each seed: the capture again with its dual-camera second images (`mitsuface synth --stereo`
into ``--stereo-root``, same seed, size and spp: the main photos are byte-identical to the ones the
existing alignment ``--align`` was made from, which is checked), a copy of that alignment run, and
`pipeline._metric_scale` (the `mitsuface align` step 4) applied to the copy. Reported per seed:
the estimated scale s, the true one (the similarity scale of the unscaled fitted head's face crop
onto the truth's, same topology), the fitted head's face-crop scan-to-mesh median before / after
(`evaluate.geometry_errors`, rigid ICP), and per view the rotation / translation errors of
`evaluate.evaluate_run` before / after; medians over seeds. Seconds of the scale step per capture
(one run each, load average recorded). Poses after: :func:`mitsuface.metric_scale.view_cameras`
(each view at its own stereo depth). Writes ``--out`` (default benchmarks/results/metric_scale.json).
"""
import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import machine, write_json  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
VIEWS = ("front", "left45", "right45", "left90", "right90")


def stereo_capture(capture: Path, root: Path, seed: int, spp: int) -> Path:
    """The capture with its second images, made once (resumable); main photos checked identical."""
    subj = json.loads((capture / "truth" / "subject.json").read_text())
    dst = root / capture.name
    if not (dst / "truth" / "subject.json").is_file():
        subprocess.run([sys.executable, "-m", "mitsuface", "synth", "--seed", str(seed), "--out",
                        str(dst), "--size", str(subj["size"]), "--spp", str(spp), "--stereo"],
                       check=True, capture_output=True)
    for v in subj["views"]:
        if (dst / "capture" / f"{v}.jpg").read_bytes() != (capture / "capture" / f"{v}.jpg").read_bytes():
            raise SystemExit(f"{dst}: {v}.jpg differs from {capture} (other spp/size?)")
    return dst


def head_numbers(run: Path, truth: Path, t) -> dict:
    from mitsuface.evaluate import align_rigid_landmarks, face_crop, geometry_errors, load_mesh_file
    from mitsuface.project_photons import fitted_head
    tm = load_mesh_file(truth / "mesh.ply")
    head = fitted_head(run, t)
    ge = geometry_errors(head, tm)
    tv = np.asarray(tm.vertices, np.float64)
    crop = face_crop(tv, tv[np.argmax(tv[:, 2])])
    k = align_rigid_landmarks(np.asarray(head.vertices, np.float64)[crop], tv[crop], scale=True)[2]
    return {"face_crop_median_mm": round(float(np.nanmedian(ge.errors_m[ge.crop]) * 1e3), 4),
            "similarity_scale_to_truth": round(float(k), 5)}


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", default="1-10")
    ap.add_argument("--align", default="runs/align_bench3/align{seed:04d}-dense",
                    help="existing alignment run per seed (pattern)")
    ap.add_argument("--capture", default="runs/bench/segment_captures/seed{seed:04d}_512_16",
                    help="the capture that alignment was made from (pattern)")
    ap.add_argument("--spp", type=int, default=16, help="synth spp of those captures")
    ap.add_argument("--stereo-root", default="runs/bench/stereo_captures")
    ap.add_argument("--runs", default="runs/bench/metric_scale")
    ap.add_argument("--out", default=str(REPO / "benchmarks" / "results" / "metric_scale.json"))
    ap.add_argument("--label", default="", help="a name for this set of seeds in the JSON")
    a = ap.parse_args()
    from mitsuface.cli import _parse_seeds
    from mitsuface.evaluate import evaluate_run
    from mitsuface.pipeline import _metric_scale
    from mitsuface.template import load_template
    t = load_template("makehuman")
    seeds = _parse_seeds(a.seeds)
    out = Path(a.out)
    doc = json.loads(out.read_text()) if out.is_file() else {}
    key = a.label or a.seeds
    res = {"machine": machine(), "seeds": seeds, "align": a.align, "capture": a.capture,
           "timing_note": "seconds of the scale step (one run per capture)", "per_seed": {}}
    for seed in seeds:
        src, cap = REPO / a.align.format(seed=seed), REPO / a.capture.format(seed=seed)
        scap = stereo_capture(cap, REPO / a.stereo_root, seed, a.spp)
        run = REPO / a.runs / key.replace(",", "_") / f"seed{seed:04d}"
        if run.exists():
            shutil.rmtree(run)
        shutil.copytree(src, run)
        (run / "metric_scale.json").unlink(missing_ok=True)
        ident = json.loads((run / "identity.json").read_text())
        ident.pop("scale", None)
        views = sorted(p.stem for p in (run / "poses").glob("*.json") if not p.stem.endswith(".info"))
        before_head = head_numbers(run, cap / "truth", t)
        before = evaluate_run(run, cap / "truth")["views"]
        load0 = os.getloadavg()[0]
        t0 = time.perf_counter()
        ident = _metric_scale(run, scap, t, ident, views, False)
        secs = time.perf_counter() - t0
        after_head = head_numbers(run, cap / "truth", t)
        after = evaluate_run(run, cap / "truth")["views"]
        rec = json.loads((run / "metric_scale.json").read_text())
        s, k = ident.get("scale"), before_head["similarity_scale_to_truth"]
        res["per_seed"][str(seed)] = {
            "scale": s, "scale_true": k,
            "scale_error_pct": None if s is None else round(100 * (s / k - 1), 3),
            "views_used": [rec["stereo_views"][i] for i in rec.get("used", [])],
            "per_view_scale": {rec["stereo_views"][i]: rec["views"][i].get("s_view")
                               for i in range(len(rec.get("views", [])))},
            "head_before": before_head, "head_after": after_head,
            "views": {v: {m: [round(before[v][m], 3), round(after[v][m], 3)]
                          for m in ("rotation_error_deg", "translation_error_mm",
                                    "translation_error_mm_head_aligned") if m in before[v]}
                      for v in before},
            "seconds": round(secs, 2), "loadavg_1min": round(load0, 2)}
        print(f"seed {seed}: s {s} (true {k}), head {before_head['face_crop_median_mm']} -> "
              f"{after_head['face_crop_median_mm']} mm, {secs:.1f} s", flush=True)
        ps = res["per_seed"]
        med = {"scale_abs_error_pct": float(np.median([abs(r["scale_error_pct"]) for r in ps.values()
                                                      if r["scale_error_pct"] is not None])),
               "face_crop_median_mm": [float(np.median([r["head_before"]["face_crop_median_mm"] for r in ps.values()])),
                                       float(np.median([r["head_after"]["face_crop_median_mm"] for r in ps.values()]))]}
        for v in VIEWS:
            for m in ("translation_error_mm", "translation_error_mm_head_aligned"):
                rows = [r["views"][v][m] for r in ps.values() if m in r["views"].get(v, {})]
                if rows:
                    med[f"{m}_{v}"] = [float(np.median([x[0] for x in rows])),
                                       float(np.median([x[1] for x in rows]))]
        res["median"] = med
        doc[key] = res
        write_json(out, doc)


if __name__ == "__main__":
    main()
