"""docs/surrogate_fig4.png: the paper's Figure 4 for one synthetic view, through ``surrogate_view``.

Synthetic subject (seed 1, cached 512 px capture ``runs/bench/segment_captures/seed0001_512_16``,
made by ``mitsuface synth`` if missing), view ``front`` or ``left45``; the *current geometry* is
the neutral template seen from the truth camera (the aligned pose). Panels, left to right:

1. the photo I^R;
2. the current geometry: ambient render of the template (template albedo);
3. zoom on the photo with the render's label boundaries Seg(I^S) drawn in (before the warp);
4. the same zoom of the warped photo I^W = η(I^R, f) (after the warp);
5. the surrogate texture rendered back on the current geometry (ambient light);
6. the surrogate texture T (UV space) and 7. its coverage mask (white = photo colour).

    .venv/bin/python tools/make_surrogate_fig4.py [front|left45]   (about 1 min on 2 cores)
"""
import json
import sys
from pathlib import Path

import cv2
import numpy as np

from mitsuface.camera import Camera
from mitsuface.detect_landmarks import detect_landmarks, load_rgb8
from mitsuface.imageio import linear_to_srgb8, save_png_srgb8
from mitsuface.project_photons import render_segmentation, surrogate_view
from mitsuface.render import render
from mitsuface.segment_face import segment_face
from mitsuface.synth import synthesize
from mitsuface.template import load_template
from mitsuface.warp_flow import dirichlet_mask

CAPTURE = Path("runs/bench/segment_captures/seed0001_512_16")


def _contours(img8, labels):
    out = img8.copy()
    out[dirichlet_mask(labels)] = (255, 255, 0)
    return out


def main(view="front", tex_size=1024, panel=320):
    if not (CAPTURE / "truth" / "views.json").is_file():
        synthesize(1, CAPTURE, size=512, spp=16, progress=False)
    t = load_template("makehuman")
    cam = Camera.from_json(json.loads((CAPTURE / "truth" / "views.json").read_text())[view]["camera"])
    photo8 = load_rgb8(CAPTURE / "capture" / f"{view}.jpg")
    seg_r = render_segmentation(t, t.mesh, cam)
    seg_photo = segment_face(photo8, detect_landmarks(photo8), prior=seg_r)
    tex, warped, info = surrogate_view(photo8, seg_photo, t, t.mesh, cam, view, tex_size)
    geo8 = linear_to_srgb8(render(t.mesh, t.albedo, cam, "ambient", spp=32))
    back8 = linear_to_srgb8(render(t.mesh, tex.texture, cam, "ambient", spp=32))
    warped8 = linear_to_srgb8(warped)
    ys, xs = np.nonzero((seg_r >= 2) & (seg_r <= 9))                 # the inner face features
    cy, cx, half = (ys.min() + ys.max()) // 2, (xs.min() + xs.max()) // 2, \
        max(ys.max() - ys.min(), xs.max() - xs.min()) // 2 + 8
    zoom = lambda a: a[max(cy - half, 0):cy + half, max(cx - half, 0):cx + half]  # noqa: E731
    sq = lambda a: cv2.resize(a, (panel, panel), interpolation=cv2.INTER_AREA)  # noqa: E731
    sqn = lambda a: cv2.resize(a, (panel, panel), interpolation=cv2.INTER_NEAREST)  # noqa: E731
    cov8 = np.repeat((np.clip(tex.coverage, 0, 1) * 255).astype(np.uint8)[..., None], 3, 2)
    panels = [sq(photo8), sq(geo8), sqn(zoom(_contours(photo8, seg_r))),
              sqn(zoom(_contours(warped8, seg_r))), sq(back8),
              sq(linear_to_srgb8(tex.texture)), sq(cov8)]
    gap = np.full((panel, 6, 3), 255, np.uint8)
    row = np.concatenate(sum(([p, gap] for p in panels), [])[:-1], axis=1)
    out = Path(f"docs/surrogate_fig4_{view}.png")
    save_png_srgb8(out, row)
    print("wrote", out, {k: info[k] for k in ("mean_iou_before", "mean_iou_after")})


if __name__ == "__main__":
    main(*sys.argv[1:2])
