"""The whole flow in one screen: each job is one documented function calling the stages in order.

Jobs available now:

* :func:`render_template` — the template (with expression weights) from an orbit camera under
  SH, environment-map or ambient lighting, written as PNG (sRGB) or EXR (linear).
* :func:`demo` — the embedded demo: template renders at several yaws and expressions, a
  contact sheet, and a JSON summary, in a run folder.

Later stages (alignment §4.1, surrogate textures §4.2, refinement §4.3–4.4, de-lighting §5, rig §7)
plug in here as they land.
"""
from __future__ import annotations

import json
import os
import time
from pathlib import Path

import numpy as np

from mitsuface.errors import InputError

#: Camera used for template renders: distance from the head joint (m), vertical field of view.
ORBIT_DISTANCE_M = 0.75
ORBIT_FOV_DEG = 24.0
#: Where the orbit camera looks (m, world): slightly in front of and above the head joint.
ORBIT_TARGET = (0.0, 0.0, 0.02)


def default_lighting(kind: str, envmap: str | None = None):
    """Lighting for ``kind`` in {"sh", "env", "ambient"}.

    "sh": the order-2 SH projection (9×3) of the built-in studio environment; "env": that HDR
    environment (or the EXR at ``envmap``); "ambient": constant unit radiance.
    """
    from mitsuface import sh
    from mitsuface.envmap import default_envmap
    from mitsuface.types import LightingSH
    if kind == "ambient":
        return "ambient"
    if kind == "env":
        if envmap is not None:
            if not Path(envmap).is_file():
                raise InputError(f"--envmap '{envmap}': file not found")
            return str(envmap)
        return default_envmap()
    if kind == "sh":
        return LightingSH(sh.envmap_to_sh(default_envmap()).astype(np.float32))
    raise InputError(f"unknown lighting '{kind}': expected sh, env or ambient")


def posed_mesh(template, expressions: dict | None = None):
    """The template's mesh with expression weights applied. Unknown names → InputError."""
    expressions = expressions or {}
    unknown = [k for k in expressions if k not in template.expression_names]
    if unknown:
        raise InputError(f"unknown expression(s) {', '.join(unknown)} for template "
                         f"'{template.name}'; try 'mitsuface template info'")
    return template.mesh.with_vertices(template.shape(expression=expressions or None))


def orbit_camera(yaw_deg: float, pitch_deg: float, size: int):
    from mitsuface.camera import Camera
    return Camera.orbit(yaw_deg, pitch_deg, ORBIT_DISTANCE_M, width=size, height=size,
                        fov_deg=ORBIT_FOV_DEG, target=ORBIT_TARGET)


def render_template(template="makehuman", expressions=None, yaw_deg=0.0, pitch_deg=0.0,
                    lighting="sh", out="render.png", size=512, spp=64, seed=0, envmap=None):
    """Render the template head and write ``out`` (.png sRGB or .exr linear). Returns the path."""
    from mitsuface.imageio import save_exr, save_png
    from mitsuface.render import render
    from mitsuface.template import load_template
    out = Path(out)
    if out.suffix.lower() not in (".png", ".exr"):
        raise InputError(f"--out '{out}': expected a .png or .exr file name")
    if out.is_dir():
        raise InputError(f"--out '{out}': is a directory, expected an image file name")
    if not 16 <= size <= 8192:
        raise InputError(f"--size {size}: expected 16..8192 pixels")
    if not 1 <= spp <= 65536:
        raise InputError(f"--spp {spp}: expected 1..65536 samples per pixel")
    if not np.isfinite(yaw_deg):
        raise InputError(f"--yaw {yaw_deg}: expected a finite angle in degrees")
    if not -90 < pitch_deg < 90:
        raise InputError(f"--pitch {pitch_deg}: expected an angle in (-90, 90) degrees")
    t = load_template(template) if isinstance(template, (str, os.PathLike)) else template
    mesh = posed_mesh(t, expressions)
    img = render(mesh, t.albedo, orbit_camera(yaw_deg, pitch_deg, size),
                 default_lighting(lighting, envmap), spp=spp, seed=seed)
    try:
        (save_png if out.suffix.lower() == ".png" else save_exr)(out, img)
    except OSError as exc:
        raise InputError(f"--out '{out}': cannot write ({exc.strerror or exc})") from None
    return out


DEMO_SHOTS = (
    # (file stem, yaw, expression weights, lighting)
    ("yaw000_neutral", 0.0, {}, "sh"),
    ("yaw045_neutral", 45.0, {}, "sh"),
    ("yaw090_neutral", 90.0, {}, "sh"),
    ("yaw000_jawOpen", 0.0, {"jawOpen": 0.8}, "sh"),
    ("yaw020_smile", 20.0, {"mouthSmileLeft": 1.0, "mouthSmileRight": 1.0}, "sh"),
    ("yaw-30_env", -30.0, {}, "env"),
    ("yaw000_ambient", 0.0, {}, "ambient"),
)


def contact_sheet(images, labels, out):
    """Tile (h, w, 3) linear images in one row with labels; write an sRGB PNG."""
    import cv2
    from mitsuface.imageio import linear_to_srgb8, save_png_srgb8
    tiles = []
    for img, label in zip(images, labels):
        t = np.ascontiguousarray(linear_to_srgb8(img))
        cv2.putText(t, label, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1,
                    cv2.LINE_AA)
        tiles.append(t)
    save_png_srgb8(out, np.concatenate(tiles, axis=1))


def demo(out="runs/demo", size=384, spp=32, template="makehuman"):
    """Embedded demo: template renders (views, expressions, lightings) into a new run folder.

    Never overwrites: if ``out`` exists and is not empty, results go to ``out-2``, ``out-3``...
    Returns the run folder.
    """
    from tqdm import tqdm
    from mitsuface.imageio import save_png
    from mitsuface.render import render
    from mitsuface.template import load_template, template_info
    run = _new_run_dir(Path(out))
    t0 = time.time()
    t = load_template(template)
    images, labels, files = [], [], []
    for stem, yaw, expr, light in tqdm(DEMO_SHOTS, desc="demo renders", unit="img"):
        img = render(posed_mesh(t, expr), t.albedo, orbit_camera(yaw, 0.0, size),
                     default_lighting(light), spp=spp, seed=0)
        save_png(run / f"{stem}.png", img)
        images.append(img)
        labels.append(stem)
        files.append(f"{stem}.png")
    contact_sheet(images, labels, run / "contact_sheet.png")
    summary = {"template": template_info(t), "images": files, "size": size, "spp": spp,
               "seconds": round(time.time() - t0, 2)}
    _write_json_atomic(run / "summary.json", summary)
    return run


def _new_run_dir(base: Path) -> Path:
    cand, k = base, 1
    while cand.exists() and any(cand.iterdir()):
        k += 1
        cand = base.with_name(f"{base.name}-{k}")
    cand.mkdir(parents=True, exist_ok=True)
    return cand


def _write_json_atomic(path: Path, obj) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(obj, indent=2))
    os.replace(tmp, path)
