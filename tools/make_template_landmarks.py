"""Make the template ↔ MediaPipe landmark correspondence (§4.1, "hand-labelled once per tracker").

Renders the textured template from the front and ±30° yaw (orbit camera and SH lighting of
:mod:`mitsuface.pipeline`), detects the 478 FaceLandmarker points in each render, casts the exact
ray through each sub-pixel landmark onto the template surface, and keeps the landmarks whose
three 3-D points agree within ``--tol-mm`` (silhouette/contour points slide over the surface
with the view and fail this test). A kept landmark is stored as the one of its three surface hits closest to
their mean: face id + barycentrics, in
``mitsuface/data/landmarks_<template>_mediapipe.json``. Load it with
:func:`mitsuface.detect_landmarks.template_landmark_points`.

    .venv/bin/python tools/make_template_landmarks.py            # about 15 s on 2 cores
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import numpy as np

VERSION = 1
YAWS = (0.0, 30.0, -30.0)


def detect_on_surface(template, yaw_deg: float, size: int, spp: int):
    """Render, detect, ray-cast. Returns (Landmarks, raycast dict) or raises if no face."""
    from mitsuface.detect_landmarks import detect_landmarks
    from mitsuface.imageio import linear_to_srgb8
    from mitsuface.pipeline import default_lighting, orbit_camera
    from mitsuface.render import raycast_pixels, render
    cam = orbit_camera(yaw_deg, 0.0, size)
    img = linear_to_srgb8(render(template.mesh, template.albedo, cam, default_lighting("sh"),
                                 spp=spp, seed=0))
    lm = detect_landmarks(img)
    if lm is None:
        raise RuntimeError(f"no face detected in the template render at yaw {yaw_deg}")
    return lm, raycast_pixels(template.mesh, cam, lm.xy)


def make_correspondence(template, size=512, spp=32, tol_mm=3.0) -> dict:
    hits = [detect_on_surface(template, yaw, size, spp)[1] for yaw in YAWS]
    pos = np.stack([h["position"] for h in hits])  # (3, L, 3)
    ok = np.all(np.stack([h["mask"] for h in hits]), axis=0)
    spread = np.full(pos.shape[1], np.inf)
    for a in range(len(YAWS)):
        for b in range(a + 1, len(YAWS)):
            d = np.linalg.norm(pos[a] - pos[b], axis=1) * 1e3
            spread = np.where(np.isfinite(spread), np.maximum(spread, d), d)
    spread[~ok] = np.inf
    keep = np.nonzero(spread <= tol_mm)[0]
    # The stored point: of the three hits, the one closest to their mean (on the surface).
    mean = pos[:, keep].mean(axis=0)
    best = np.argmin(np.linalg.norm(pos[:, keep] - mean[None], axis=2), axis=0)  # (K,)
    face_id = np.array([hits[b]["face_id"][i] for b, i in zip(best, keep)])
    bary = np.array([hits[b]["bary"][i] for b, i in zip(best, keep)])
    bary = np.clip(bary, 0.0, 1.0)
    bary /= bary.sum(axis=1, keepdims=True)
    return {"script": "tools/make_template_landmarks.py", "version": VERSION,
            "tracker": "mediapipe_face_landmarker_478", "template": template.name,
            "n_vertices": int(template.mesh.n_vertices), "n_faces": int(template.mesh.n_faces),
            "views_yaw_deg": list(YAWS), "size": size, "spp": spp, "tol_mm": tol_mm,
            "landmark_index": keep.tolist(), "face_id": face_id.astype(int).tolist(),
            "bary": np.round(bary, 6).tolist(),
            "spread_mm": np.round(spread[keep], 3).tolist()}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--template", default="makehuman")
    ap.add_argument("--size", type=int, default=512)
    ap.add_argument("--spp", type=int, default=32)
    ap.add_argument("--tol-mm", type=float, default=3.0)
    ap.add_argument("--out", default=None, help="default: the package data file")
    args = ap.parse_args(argv)
    from mitsuface.detect_landmarks import correspondence_path
    from mitsuface.template import load_template
    t = load_template(args.template)
    d = make_correspondence(t, args.size, args.spp, args.tol_mm)
    out = Path(args.out) if args.out else correspondence_path(t.name)
    tmp = out.with_suffix(".tmp")
    tmp.write_text(json.dumps(d, separators=(",", ":")) + "\n")
    os.replace(tmp, out)
    s = np.array(d["spread_mm"])
    print(f"{out}: {len(s)} of 478 landmarks consistent within {args.tol_mm} mm "
          f"(spread median {np.median(s):.2f} mm, max {s.max():.2f} mm)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
