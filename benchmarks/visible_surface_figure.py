"""Figure: which truth vertices the capture's cameras see, and the refined errors on them.

    .venv/bin/python benchmarks/visible_surface_figure.py --seed 107 \\
        --run runs/bench/refine/s24rb1/full/seed0107 --out docs/visible_surface_107.png

Top row: the landmark-fitted start's and the refined mesh's per-vertex errors on the truth mesh
under the all-vertex protocol (``mitsuface evaluate``'s heat map, 0–1 mm). Bottom row: the same
meshes under the visible-surface protocol, the truth vertices no capture camera sees in grey.
"""
import argparse
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seed", type=int, required=True)
    ap.add_argument("--run", required=True, help="finished refine run (benchmarks/refine.py)")
    ap.add_argument("--size", type=int, default=1024, help="capture size of the truth folder")
    ap.add_argument("--out", required=True)
    a = ap.parse_args()
    import cv2
    from mitsuface.evaluate import (_load_landmarks, _same_topology_landmarks, error_heatmap,
                                    evaluation_regions, geometry_errors, load_mesh_file, truth_visible)
    from mitsuface.types import REGION_NAMES
    run = REPO / a.run
    truth_dir = REPO / "runs" / "bench" / "refine_captures" / f"seed{a.seed:04d}_{a.size}" / "truth"
    truth = load_mesh_file(truth_dir / "mesh.ply")
    tl = _load_landmarks(truth_dir / "landmarks_3d.json")
    vis = truth_visible(truth_dir, truth)
    ks = sorted(int(p.name.split("_")[1]) for p in run.glob("refine_*") if (p / "mesh.ply").is_file())
    tiles, out = [], Path(a.out)
    for protocol in ("all", "visible"):
        row = []
        for name, f in (("start", run / "landmark_fitted_start.ply"), ("refined", run / f"refine_{ks[-1]}" / "mesh.ply")):
            m = load_mesh_file(f)
            ge = geometry_errors(m, truth, tl, _same_topology_landmarks(m, truth, truth_dir / "landmarks.json"),
                                 visible=vis if protocol == "visible" else None)
            e = np.where(ge.crop, ge.errors_m * 1e3, np.nan)
            png = out.with_name(f".{out.stem}_{protocol}_{name}.png")
            error_heatmap(truth, e, png, vmax_mm=1.0)
            img = cv2.imread(str(png))
            png.unlink()
            label = f"{protocol} vertices, {name}: median {np.nanmedian(e):.3f} mm"
            cv2.putText(img, label, (10, img.shape[0] - 14), cv2.FONT_HERSHEY_SIMPLEX, 0.7, (0, 0, 0), 2)
            row.append(img)
        h = min(r.shape[0] for r in row)
        tiles.append(np.hstack([r[:h] for r in row]))
    w = min(t.shape[1] for t in tiles)
    out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(out), np.vstack([t[:, :w] for t in tiles]), [cv2.IMWRITE_PNG_COMPRESSION, 9])
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
