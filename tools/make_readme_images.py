"""Render the template-head pictures shown in README.md ("The template head") into docs/.

    .venv/bin/python tools/make_readme_images.py [--size 384] [--spp 64] [--out docs]

Writes docs/template_yaw000.png, _yaw045, _yaw090 (neutral, SH lighting), template_jawOpen.png
(jawOpen=0.8), template_smile.png (mouthSmileLeft/Right=1), and the one-row contact sheet
docs/template_views.png (tiles at 2/3 size). Uses only the public API (mitsuface.pipeline); same seed → same bytes.
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import cv2

from mitsuface.imageio import save_png
from mitsuface.pipeline import contact_sheet, default_lighting, orbit_camera, posed_mesh
from mitsuface.render import render
from mitsuface.template import load_template

SHOTS = (
    # (file stem, label, yaw in degrees, expression weights)
    ("template_yaw000", "yaw 0", 0.0, {}),
    ("template_yaw045", "yaw 45", 45.0, {}),
    ("template_yaw090", "yaw 90", 90.0, {}),
    ("template_jawOpen", "jawOpen=0.8", 20.0, {"jawOpen": 0.8}),
    ("template_smile", "smile", 20.0, {"mouthSmileLeft": 1.0, "mouthSmileRight": 1.0}),
)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=384)
    ap.add_argument("--spp", type=int, default=64)
    ap.add_argument("--out", default=str(Path(__file__).resolve().parents[1] / "docs"))
    args = ap.parse_args(argv)
    out = Path(args.out)
    t0 = time.time()
    t = load_template()
    light = default_lighting("sh")
    images, labels = [], []
    for stem, label, yaw, expr in SHOTS:
        img = render(posed_mesh(t, expr), t.albedo, orbit_camera(yaw, 0.0, args.size), light,
                     spp=args.spp, seed=0)
        path = save_png(out / f"{stem}.png", img)
        print(f"wrote {path} ({path.stat().st_size // 1024} KB)")
        images.append(img)
        labels.append(label)
    sheet = out / "template_views.png"                    # tiles at 2/3 size keep it < 400 KB
    tile = max(64, args.size * 2 // 3)
    contact_sheet([cv2.resize(i, (tile, tile), interpolation=cv2.INTER_AREA) for i in images],
                  labels, sheet)
    print(f"wrote {sheet} ({sheet.stat().st_size // 1024} KB) in {time.time() - t0:.1f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
