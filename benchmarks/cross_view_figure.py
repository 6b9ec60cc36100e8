"""Picture of L_xview's input (docs/cross_view_parallax.png): the front photo projected onto the
landmark-fitted start mesh and seen from the left 45° camera, the left 45° photo, the DIS flow
between them (|g|, px) and the depth change it triangulates (n·(X* − x⁰), mm; red = the surface
should come out, blue = go in), against the true one (start → truth surface along the normal).

    .venv/bin/python benchmarks/cross_view_figure.py [--run RUN] [--capture CAPTURE]

Defaults: seed 21's 512-px capture and the truth-camera refine run of the 512-px diagnosis
(``benchmarks/refine.py --anchor-diag --align-tag a512``), whose ``start/`` and ``align/poses``
are used. Writes the PNG and prints the correlation of the triangulated and the true depth change.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def main():
    import cv2
    from mitsuface.camera import Camera
    from mitsuface.cross_view import pair_terms
    from mitsuface.detect_landmarks import load_rgb8
    from mitsuface.evaluate import CROP_RADIUS, align_rigid_landmarks, face_crop, load_mesh_file
    from mitsuface.imageio import linear_to_srgb8, srgb_decode
    from mitsuface.project_photons import project_photons
    from mitsuface.refine_run import render_view
    from mitsuface.render import raycast_pixels
    from mitsuface.template import load_template
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--capture", default=str(ROOT / "runs/bench/refine_captures/seed0021_512"))
    ap.add_argument("--run", default=str(ROOT / "runs/bench/refine/anchor_diag_a512/"
                                         "truth_cams_truth_seg_outer/seed0021"))
    ap.add_argument("--src", default="front")
    ap.add_argument("--dst", default="left45")
    ap.add_argument("--out", default=str(ROOT / "docs" / "cross_view_parallax.png"))
    ap.add_argument("--stage", default="start", help="the run stage whose mesh is v^k (start, refine_0, ...)")
    a = ap.parse_args()
    cap, run = Path(a.capture), Path(a.run)
    t = load_template("makehuman")
    start = t.mesh.with_vertices(np.load(run / a.stage / "vertices.npy"))
    cams = {v: Camera.from_json((run / "align" / "poses" / f"{v}.json").read_text()) for v in (a.src, a.dst)}
    photo = {v: srgb_decode(load_rgb8(cap / "capture" / f"{v}.jpg").astype(np.float32) / 255).astype(np.float32)
             for v in cams}
    seg = cv2.imread(str(run / "align" / "segmentation" / f"{a.dst}_photo.png"), cv2.IMREAD_UNCHANGED)
    face = seg > 0
    tex, _ = project_photons(photo[a.src], start, cams[a.src], 1024)
    pr = pair_terms(start, photo[a.src], cams[a.src], photo[a.dst], cams[a.dst], face, 1024, stride=1,
                    texture_j=tex)
    img = render_view(start, tex, cams[a.dst], spp=16)   # the render pair_terms flowed (shown)
    # the true depth change: the truth surface (in the start's frame) along the start normal
    truth = load_mesh_file(cap / "truth" / "mesh.ply")
    vt = truth.vertices.astype(np.float64)
    crop = face_crop(vt, vt[np.argmax(vt[:, 2])], CROP_RADIUS)
    R, tg = align_rigid_landmarks(start.vertices.astype(np.float64)[crop], vt[crop])
    truth = truth.with_vertices(((vt - tg) @ R).astype(np.float32))
    x0 = np.einsum("jc,jcd->jd", pr.samples.bary.astype(np.float64),
                   start.vertices.astype(np.float64)[start.faces[pr.samples.face]])
    hit = raycast_pixels(truth, cams[a.src], cams[a.src].project(x0))
    true_dz = ((np.nan_to_num(hit["position"]) - x0) * pr.normals).sum(1)
    est_dz = ((pr.points - x0) * pr.normals).sum(1)
    ok = hit["mask"]
    corr = float(np.corrcoef(est_dz[ok], true_dz[ok])[0, 1])
    h, w = face.shape
    px = pr.samples.pixel.astype(np.int64)

    def dz_map(val):
        m = np.full((h, w, 3), 255, np.uint8)
        c = np.clip(val / 1.5e-3, -1, 1)
        col = np.stack([255 * (1 - np.maximum(c, 0)), 255 * (1 - np.abs(c)), 255 * (1 + np.minimum(c, 0))], 1)
        m[px[:, 1], px[:, 0]] = col.astype(np.uint8)   # BGR: blue = in (c < 0), red = out
        return m
    g = np.linalg.norm(pr.target_k - pr.samples.pixel, axis=1)
    gm = np.zeros((h, w), np.float32)
    gm[px[:, 1], px[:, 0]] = g
    gm = cv2.applyColorMap(np.clip(gm / 6.0 * 255, 0, 255).astype(np.uint8), cv2.COLORMAP_VIRIDIS)
    tiles = [cv2.cvtColor(linear_to_srgb8(img), cv2.COLOR_RGB2BGR),
             cv2.cvtColor(linear_to_srgb8(photo[a.dst]), cv2.COLOR_RGB2BGR), gm,
             dz_map(est_dz), dz_map(np.where(ok, true_dz, 0))]
    names = [f"{a.src} photo on start, seen from {a.dst}", f"{a.dst} photo", "|g| (0-6 px)",
             "triangulated depth change (+-1.5 mm)", "true depth change"]
    ys, xs = np.nonzero(face)
    y0, y1, x0b, x1 = max(ys.min() - 8, 0), min(ys.max() + 8, h), max(xs.min() - 8, 0), min(xs.max() + 8, w)
    out = []
    for tile, nm in zip(tiles, names):
        tile = np.concatenate([np.full((18, x1 - x0b, 3), 255, np.uint8), tile[y0:y1, x0b:x1]], 0)
        cv2.putText(tile, nm, (4, 13), cv2.FONT_HERSHEY_SIMPLEX, 0.36, (0, 0, 0), 1, cv2.LINE_AA)
        out.append(tile)
    cv2.imwrite(a.out, np.concatenate(out, 1))
    print(json.dumps({"out": a.out, "samples": int(len(g)), "corr_triangulated_vs_true_depth_change": round(corr, 3),
                      "median_abs_true_mm": round(float(1e3 * np.median(np.abs(true_dz[ok]))), 3),
                      "median_abs_triangulated_mm": round(float(1e3 * np.median(np.abs(est_dz))), 3),
                      "median_abs_error_mm": round(float(1e3 * np.median(np.abs(est_dz[ok] - true_dz[ok]))), 3),
                      **pr.info}))


if __name__ == "__main__":
    main()
