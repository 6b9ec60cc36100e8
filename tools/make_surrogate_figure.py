"""docs/surrogate_front.png: photo, render, surrogate texture and coverage (like the paper's Fig. 4).

Synthetic subject (seed 1), front view at 384 px under the capture's SH lighting; the photo is
projected with the truth camera and geometry (f = 0) into a 512² surrogate texture, which is
rendered back under ambient light. About 15 s on 2 cores.
"""
import sys
from pathlib import Path

import cv2
import numpy as np

from mitsuface.imageio import linear_to_srgb8, save_png_srgb8
from mitsuface.project_photons import project_photons
from mitsuface.render import render
from mitsuface.synth import head_lighting, make_subject, view_camera, world_environment
from mitsuface.template import load_template


def main(out="docs/surrogate_front.png", size=384, tex_size=512):
    t = load_template("makehuman")
    s = make_subject(t, 1, albedo_size=tex_size)
    yaw, cam = view_camera("front", 1, size)
    photo = render(s.mesh, s.albedo, cam, head_lighting("sh", world_environment("sh", 1), yaw), spp=32)
    prev = cv2.resize(t.albedo.astype(np.float32), (tex_size, tex_size), interpolation=cv2.INTER_AREA)
    tex, cov = project_photons(photo, s.mesh, cam, tex_size, prev, p=4.0)
    back = render(s.mesh, tex, cam, "ambient", spp=32)
    sq = lambda a: cv2.resize(a, (size, size), interpolation=cv2.INTER_AREA)  # noqa: E731
    panels = [linear_to_srgb8(photo), linear_to_srgb8(back), sq(linear_to_srgb8(tex)),
              sq(np.repeat((np.clip(cov, 0, 1) * 255).astype(np.uint8)[..., None], 3, 2))]
    gap = np.full((size, 6, 3), 255, np.uint8)
    row = np.concatenate(sum(([p, gap] for p in panels), [])[:-1], axis=1)
    save_png_srgb8(out, row)
    print("wrote", out, "(photo | ambient render of the surrogate | surrogate texture | coverage)")


if __name__ == "__main__":
    main(*sys.argv[1:2])
