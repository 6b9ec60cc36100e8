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
import sys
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


def demo(out="runs/demo", size=384, spp=32, template="makehuman", refine=True):
    """Embedded demo: template renders (views, expressions, lightings) into a new run folder, and
    (``refine``) the geometry refinement of one small synthetic subject with an HTML report.

    Refinement: :data:`~mitsuface.refine_run.DEMO_SUBJECT` synthesized into ``RUN/subject``,
    :func:`~mitsuface.refine_run.refine_capture` with :data:`~mitsuface.refine_run.DEMO_CONFIG`
    (a stage config TOML) into ``RUN/refine``, and :func:`~mitsuface.refine_run.refine_report` → ``RUN/report.html``
    (before/after scan-to-mesh error maps from front and side, the numbers, the renders).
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
               "seconds_renders": round(time.time() - t0, 2)}
    if refine:
        from mitsuface.refine_run import (DEMO_CONFIG, DEMO_SUBJECT, load_config, refine_capture,
                                          refine_report)
        from mitsuface.synth import synthesize
        t1 = time.time()
        d = DEMO_SUBJECT
        synthesize(d["seed"], run / "subject", views=d["views"], size=d["size"], spp=d["spp"],
                   stereo=d.get("stereo", False), progress=False)
        # the preset on the demo subject's three views (the preset itself uses all five)
        refine_capture(run / "subject", run / "refine",
                       load_config(DEMO_CONFIG, views=tuple(d["views"])))
        numbers = refine_report(run / "refine", run / "subject", run / "report.html",
                                title=f"mitsuface refine: synthetic subject {d['seed']}")
        summary["refine"] = {"report": "report.html", "subject": d, "errors": numbers["errors"],
                             "validity": numbers["validity"],
                             "seconds": round(time.time() - t1, 2)}
    summary["seconds"] = round(time.time() - t0, 2)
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


# ------------------------------------------------------------------------------ §4.1 alignment
#: Lighting is estimated on renders downsampled by this factor (17 basis renders per view).
ALIGN_LIGHT_DOWNSAMPLE = 4
ALIGN_LIGHT_SPP = 16
_PROFILE_YAW = {"left90": 90.0, "right90": -90.0}
#: A profile view's landmark pose (PnP) more than this far (degrees) from the front view's pose
#: turned by the nominal ±90° is a wrong detection and gets the prior instead. Measured on seeds
#: 63, 65, 67–70 (1024 px): the two profiles the landmarker found (right 90° of 68 and 70) were
#: 49.6° and 42.2° from that turned front PnP pose and ended 44.5° and 58.1° off the truth; the
#: truth views themselves are 3.8–7.6° from the truth front turned by ±90°, and every ±45° PnP
#: pose was within 10.4° of the front PnP pose turned by ±45°.
PROFILE_PLAUSIBLE_DEG = 20.0

#: Views whose cameras :func:`bundle_aligned` re-solves together at the end of
#: :func:`align_capture` (front and ±45°; a profile joins only through the gate of
#: :data:`PROFILE_GATE_DEG` and is re-gauged onto them, :data:`PROFILE_REGAUGE`: profile
#: cameras are the least accurate, and one in the bundle turns every other camera), and the
#: settings of
#: that bundle adjustment (:class:`mitsuface.refine_run.RefineConfig` fields): those of the
#: start bundle of ``scenes/refine_xview.toml``, so a refine run of that preset on these three
#: views reuses it (the preset's five views since session 22 get their own five-view bundle,
#: started from these cameras).
ALIGN_BUNDLE_VIEWS = ("front", "left45", "right45")
#: :func:`bundle_aligned` runs on photos of at least this long side (px). Measured at 1024 px
#: (three views, seeds 72–86: README; front + left 45° only, seeds 77 / 80 / 82: their relative
#: rotation error 2.88 / 1.18 / 4.78 → 0.10 / 0.12 / 0.09°); on the 320-px two-view test capture
#: it made that relative pose worse (2.0 → 2.9°), so smaller photos keep their landmark poses.
ALIGN_BUNDLE_MIN_PX = 1024
ALIGN_BUNDLE = {"size": 512, "texture_size": 1024, "xview_bundle_size": 1024,
                "xview_bundle_rounds": 4, "xview_regauge": "icp_average"}
#: (``xview_regauge`` "icp_average" since session 21: the set half-way between the landmark
#: cameras' mean orientation and the place where the bundle's structure fits the fitted head,
#: :func:`mitsuface.xview_bundle.icp_regauge`; seeds 89, 91, 93–98 rotation relative to the
#: fitted head, median, 1.12 / 1.20 / 1.11° → 0.77 / 0.74 / 0.69° (fresh 99: 0.53–0.58 →
#: 0.80–0.84°), README "The head's place against the bundled cameras".)
#: A profile (``left90``/``right90``) joins the bundle when its aligned pose is within this many
#: degrees of the three-view-bundled front camera turned by the nominal ±90°
#: (:func:`gated_profiles`); the bundle is then solved again over all of them from the poses
#: before it. Measured on seeds 77, 79, 81, 82, 86 (session 18 diagnostic): profiles that ended
#: within 6° of the truth were 1.9–5.3° from that turned front, the wrong ones 11.7–45.8°; a wrong
#: profile in the bundle drags every camera (up to 53° off), good ones bring the front to
#: 0.07–0.48° on 77 / 82 (three views: 0.65 / 2.10°). None or 0: the profiles never join.
#: On fresh seeds 87 / 88 (session 19) the gate alone failed: their four profiles were all
#: placed from the pose prior (no face found), 1.6–7.4° from the turned front yet two of them
#: 7.9° and 9.8° off the truth; they joined, and seed 87's front / ±45° went from 0.56 / 0.61 /
#: 0.55° (three views) to 2.74 / 2.38 / 2.52°. Hence :data:`PROFILE_REGAUGE`, which keeps the
#: three-view front / ±45° whatever joins; the gate still keeps grossly wrong profiles out.
PROFILE_GATE_DEG = 10.0
#: With profiles in the bundle: keep the front/±45° cameras of the three-view bundle and move the
#: profiles' five-view cameras by the rigid map that carries the five-view front/±45° set onto
#: the three-view one (:func:`mitsuface.align_rigid.camera_set_map`): a profile then keeps its
#: place relative to the other cameras without turning them. Seeds 87–92 (session 19, every
#: profile joined): profile rotation relative to the fitted head, median left / right 90°
#: 1.62 / 3.23° → 0.90 / 0.75°, worst 9.76° → 1.73°; front / ±45° unchanged (README
#: "Profiles in the bundle").
PROFILE_REGAUGE = True
#: The re-gauge carries the profiles only when the rigid map leaves every front/±45° camera of
#: the five-view bundle within this many degrees of the three-view one (``worst_residual_deg``);
#: otherwise the five-view bundle is a different adjustment (the profiles dragged it) and the
#: profiles keep their aligned poses. Measured (session 20): 0.08–0.41° on the nine fresh
#: subjects 87–94, 97 whose re-gauged profiles ended 0.3–1.7° off the truth; 0.96° on seed 96,
#: whose left 90° camera (7.7° off, 2.4° from the turned front) joined, the five-view bundle
#: turned the set by 5.3°, and the re-gauged left 90° camera ended 34.4° off.
PROFILE_REGAUGE_MAX_DEG = 0.6
#: Photo regions a profile's pose prior is aligned to (:func:`profile_pose`, head fixed): the
#: face silhouette alone. Measured in session 33 (offline, on the session-32 alignments of seeds
#: 121–124, whose eight profiles were all placed from the prior; rotation relative to the front
#: camera against the truth's): with the colour-found lips and eyes as well, 122's profiles ended
#: 7.5° and 12.7° off, with the silhouette alone 0.9° and 0.6°; on the other six (from the
#: align stage's front) the lips/eye terms changed nothing.
PROFILE_REGIONS = ("face",)
#: In :func:`bundle_aligned`, place every profile that had no landmarks again from the pose prior
#: of the *bundled* front camera (:func:`profile_pose`), before the profile gate. The align
#: stage's prior is the landmark/dense front turned by ±90°, and that front can be far off: on
#: seed 121 it was 9.1° off the truth (bundled 1.1°), and its right profile ended 12.4° off
#: relative to the front (14.1° from the turned bundled front, left out of the bundle); from the
#: bundled front 4.1° (gate angle 5.3°). Session 33, same eight profiles (silhouette only): 4
#: better (121's by 1.9° and 8.0°), 4 worse by at most 0.42°.
PROFILE_REPLACE = True


def profile_pose(seg, t, identity, photo, view: str, front_camera, scale: float = 1.0,
                 segment: bool = True, regions=None):
    """The pose of a profile photo without landmarks: ``front_camera`` turned by the view's
    nominal yaw (:data:`_PROFILE_YAW`, :func:`~mitsuface.align_rigid.yawed_camera`), aligned to
    the photo's ``regions`` (default :data:`PROFILE_REGIONS`;
    :func:`~mitsuface.align_rigid.refine_poses_regions`, head fixed at ``identity``), and the
    photo's segmentation at that pose.

    seg: :mod:`mitsuface.segment_face`; identity (K,) weights; photo (H, W, 3) uint8; cameras in
    the frame of the head ``scale`` × template shape (metres; the align stage before its metric
    scale has scale 1). Returns (Camera, (H, W) uint8 photo segmentation, or None without
    ``segment``)."""
    from mitsuface.align_rigid import refine_poses_regions, yawed_camera
    from mitsuface.camera import Camera
    from mitsuface.synth import label_map
    w = np.asarray(identity, np.float32)
    mesh = t.mesh.with_vertices(t.shape(identity=w).astype(np.float32))
    fc = Camera(front_camera.K, front_camera.width, front_camera.height, front_camera.R,
                np.asarray(front_camera.t, np.float64) / scale)
    cam = yawed_camera(fc, _PROFILE_YAW[view])
    tg = _dense_targets(seg, t, mesh, photo, None, cam, PROFILE_REGIONS if regions is None else regions)
    if "face" in tg:
        _, (cam,), _ = refine_poses_regions([(tg, cam)], t, w, n_identity=0)
    photo_seg = seg.segment_face(photo, None, prior=seg.truth_to_seg(
        label_map(t, mesh, cam), t.region_names)) if segment else None
    return Camera(cam.K, cam.width, cam.height, cam.R, np.asarray(cam.t, np.float64) * scale), photo_seg


def bundle_aligned(out: Path, capture: Path, t, views, progress: bool = True,
                   min_px: int = ALIGN_BUNDLE_MIN_PX, bundle_views=ALIGN_BUNDLE_VIEWS,
                   profile_gate_deg: float | None = PROFILE_GATE_DEG,
                   profile_regauge: bool = PROFILE_REGAUGE,
                   profile_replace: bool = PROFILE_REPLACE) -> dict:
    """Cross-view bundle adjustment of the aligned cameras of :data:`ALIGN_BUNDLE_VIEWS`
    (:func:`mitsuface.refine_run.settle_cameras` with :data:`ALIGN_BUNDLE`: the cross-view flow
    of each photo's projected texture onto the other views on the fitted head of ``out``
    (:func:`mitsuface.project_photons.fitted_head`, metric scale included, as refine reads it),
    repeated rounds, the set re-gauged onto the landmark-aligned cameras, a disagreeing one left
    out of the re-gauge). The landmark alignment gives each view its own error; the bundle makes
    them agree with each other (README: alignment, "Bundle adjustment in the alignment"). Then
    the profile gate: the aligned ``left90``/``right90`` cameras (placed from landmarks or from
    the pose prior; with ``profile_replace``, :data:`PROFILE_REPLACE`, a profile without
    landmarks is first placed again from the prior of the bundled front, :func:`profile_pose`:
    its align-stage pose goes to ``out/poses_prior/``, the new one to ``poses_landmarks/`` and,
    unless it joins, ``poses/``, its photo segmentation is made again at it, and
    ``"profile_gate"`` ``"replaced"`` logs both gate angles) within ``profile_gate_deg`` of the
    bundled front turned by ±90° (:func:`gated_profiles`, :data:`PROFILE_GATE_DEG`) join, and
    the bundle is solved again over all of them from the poses before it (README: "Profiles in the bundle"); with
    ``profile_regauge`` (:data:`PROFILE_REGAUGE`) the front/±45° cameras stay those of the first
    bundle and the profiles are carried onto them, unless the carrying map leaves a front/±45°
    camera more than :data:`PROFILE_REGAUGE_MAX_DEG` off (``"regauge": {"rejected": true}``: the
    profiles keep their aligned poses and ``bundled_views`` is the three views).

    Keeps the landmark poses in ``out/poses_landmarks/<view>.json``, writes the bundled ones to
    ``out/poses/<view>.json``, re-renders ``segmentation/<view>_render.png`` and the overlay with
    them and writes ``out/bundle.json`` last (``"profile_gate"``: each profile's angle, the ones
    that joined; resumable: a run without it starts again from ``poses_landmarks``); when
    profiles joined, the front/±45° bundle before they did goes to ``out/poses_three_view/``.
    ``bundle_views``: the views to bundle (default
    :data:`ALIGN_BUNDLE_VIEWS`; only those placed from landmarks take part). Returns the bundle
    info, or ``{"skipped": why}`` when fewer than two of those views (or no front view) were
    aligned from landmarks, or a photo's long side is under ``min_px``
    (:data:`ALIGN_BUNDLE_MIN_PX`)."""
    import shutil
    from dataclasses import replace
    from mitsuface.align_rigid import pose_change
    from mitsuface.camera import Camera
    from mitsuface.project_photons import fitted_head
    from mitsuface.refine_run import RefineConfig, _load_photos, settle_cameras
    if (out / "bundle.json").is_file():
        return json.loads((out / "bundle.json").read_text())
    bviews = [v for v in bundle_views if v in views
              and json.loads((out / "poses" / f"{v}.info.json").read_text()).get("source") == "landmarks"]
    if "front" not in bviews or len(bviews) < 2:
        return {"skipped": f"{len(bviews)} of {', '.join(bundle_views)} aligned from landmarks"
                           + ("" if "front" in bviews else ", no front view")}
    shutil.rmtree(out / "poses_three_view", ignore_errors=True)   # of an earlier, unfinished try
    sizes = {}
    for v in bviews:
        c = Camera.from_json((out / "poses" / f"{v}.json").read_text())
        sizes[v] = max(c.width, c.height)
    if min(sizes.values()) < min_px:
        return {"skipped": f"photos of {min(sizes.values())} px, under {min_px} px"}
    profiles = [v for v in _PROFILE_YAW if profile_gate_deg and v in views and v not in bviews
                and (out / "poses" / f"{v}.json").is_file()]
    (out / "poses_landmarks").mkdir(exist_ok=True)
    for v in bviews + profiles:
        kept = out / "poses_landmarks" / f"{v}.json"
        if not kept.is_file():
            shutil.copyfile(out / "poses" / f"{v}.json", kept.with_suffix(".tmp"))
            os.replace(kept.with_suffix(".tmp"), kept)
    cams = {v: Camera.from_json((out / "poses_landmarks" / f"{v}.json").read_text()) for v in bviews}
    photos = _load_photos(out, capture, bviews)
    mesh = fitted_head(out, t)
    cfg = replace(RefineConfig(), views=list(bviews), front="front", **ALIGN_BUNDLE)
    new, info = settle_cameras(mesh, bviews, cams, photos, cfg, progress, 0)
    gate = None
    replaced = {}
    seg = _segment_module()
    if profiles and profile_replace and seg is not None:
        replaced = _replace_profiles(out, capture, t, [
            v for v in profiles
            if json.loads((out / "poses" / f"{v}.info.json").read_text()).get("source") == "prior"],
            new["front"], seg)
    if profiles:
        pcams = {v: Camera.from_json((out / "poses_landmarks" / f"{v}.json").read_text()) for v in profiles}
        joined, angles = gated_profiles(pcams, new["front"], profile_gate_deg)
        gate = {"max_deg": profile_gate_deg, "angles_deg": {v: round(d, 3) for v, d in angles.items()},
                "joined": joined}
        if replaced:
            gate["replaced"] = {v: {"align_stage_angle_deg": round(d, 3),
                                    "angle_deg": round(angles[v], 3)} for v, d in replaced.items()}
            left = [v for v in replaced if v not in joined]
            if left:   # their segmentation is now that of the new pose: so is their pose
                write_bundled_poses(out, t, mesh, {v: pcams[v] for v in left},
                                    _load_photos(out, capture, left))
        if joined:   # again over all of them, from the poses before the bundle
            gate["three_view_change_from_landmarks"] = {
                v: dict(zip(("rotation_deg", "centre_mm"), (round(x, 4) for x in pose_change(new[v], cams[v]))))
                for v in bviews}
            (out / "poses_three_view").mkdir(exist_ok=True)
            for v in bviews:   # the front/±45° bundle before the profiles joined, for comparison
                _write_json_atomic(out / "poses_three_view" / f"{v}.json", json.loads(new[v].to_json()))
            three, three_views, three_info = dict(new), list(bviews), info
            bviews = bviews + joined
            cams.update({v: pcams[v] for v in joined})
            photos.update(_load_photos(out, capture, joined))
            new, info = settle_cameras(mesh, bviews, cams, photos, replace(cfg, views=list(bviews)),
                                       progress, 0)
            if profile_regauge:
                moved, gate["regauge"] = regauge_profiles(new, three, joined)
                if moved is None:   # the profiles keep their aligned poses
                    new, bviews, info = three, three_views, three_info
                else:
                    new = moved
    write_bundled_poses(out, t, mesh, {v: new[v] for v in bviews}, photos)
    change = {v: dict(zip(("rotation_deg", "centre_mm"), (round(x, 4) for x in pose_change(new[v], cams[v]))))
              for v in bviews}
    info = {**info, "bundled_views": bviews, "settings": dict(ALIGN_BUNDLE), "change_from_landmarks": change,
            "profile_gate": gate}
    _write_json_atomic(out / "bundle.json", info)
    return json.loads((out / "bundle.json").read_text())


def write_bundled_poses(out: Path, t, mesh, cams: dict, photos: dict) -> None:
    """``out/poses/<view>.json`` for each view → :class:`~mitsuface.camera.Camera` of ``cams``,
    with the render segmentation (``segmentation/<view>_render.png``, of ``mesh``) and the overlay
    (``overlay/<view>.png``, on the ``photos``' images) re-made for the new pose, each atomically."""
    from mitsuface.imageio import save_png_srgb8
    from mitsuface.render import raycast
    from mitsuface.synth import label_map
    seg = _segment_module()
    for v, cam in cams.items():
        if seg is not None:
            _write_png_atomic(out / "segmentation" / f"{v}_render.png",
                              seg.truth_to_seg(label_map(t, mesh, cam), t.region_names))
        save_png_srgb8(out / "overlay" / f"{v}.png",
                       _overlay(photos[v].rgb8, photos[v].landmarks, raycast(mesh, cam)["mask"]))
        _write_json_atomic(out / "poses" / f"{v}.json", json.loads(cam.to_json()))


def _replace_profiles(out: Path, capture: Path, t, views, front_camera, seg) -> dict:
    """Place the profile ``views`` (no landmarks) of the run ``out`` again from the pose prior of
    ``front_camera`` (:func:`profile_pose`, metric frame of ``identity.json``): the align-stage
    pose is kept once in ``out/poses_prior/<view>.json``, the new pose is written to
    ``poses_landmarks/<view>.json`` and the photo's segmentation at it to
    ``segmentation/<view>_photo.png`` (atomically; a resumed bundle places them again from the
    same inputs). Returns {view: gate angle (deg) of the align-stage pose against
    ``front_camera`` turned by the nominal yaw}."""
    import shutil
    from mitsuface.camera import Camera
    from mitsuface.detect_landmarks import load_rgb8
    from mitsuface.project_photons import _photo_path
    ident = json.loads((out / "identity.json").read_text())
    scale = float(ident.get("scale") or 1.0)
    (out / "poses_prior").mkdir(exist_ok=True)
    done = {}
    for v in views:
        kept = out / "poses_prior" / f"{v}.json"
        if not kept.is_file():
            shutil.copyfile(out / "poses_landmarks" / f"{v}.json", kept.with_suffix(".tmp"))
            os.replace(kept.with_suffix(".tmp"), kept)
        old = Camera.from_json(kept.read_text())
        cam, photo_seg = profile_pose(seg, t, ident["identity"], load_rgb8(_photo_path(capture, out, v)),
                                      v, front_camera, scale)
        _write_png_atomic(out / "segmentation" / f"{v}_photo.png", photo_seg)
        _write_json_atomic(out / "poses_landmarks" / f"{v}.json", json.loads(cam.to_json()))
        done[v] = gated_profiles({v: old}, front_camera, None)[1][v]
    return done


def regauge_profiles(five: dict, three: dict, profiles, max_deg: float = PROFILE_REGAUGE_MAX_DEG):
    """Carry the ``profiles`` of the five-view bundle ``five`` (view → Camera) onto the three-view
    bundle ``three`` (front/±45° → Camera) by the rigid head-frame map of five's front/±45° onto
    three's (:func:`mitsuface.align_rigid.camera_set_map`). Returns ``(cameras, info)``:
    cameras = ``three`` plus the moved profiles, or None when the map leaves one of those views
    more than ``max_deg`` off (:data:`PROFILE_REGAUGE_MAX_DEG`); info = {"set_rotation_deg",
    "set_shift_mm", "worst_residual_deg", "max_residual_deg", "rejected"}."""
    from mitsuface.align_rigid import camera_set_map, moved_camera, rotation_angle_deg
    Q, d, worst = camera_set_map(five, three, list(three))
    info = {"set_rotation_deg": round(rotation_angle_deg(Q, np.eye(3)), 4),
            "set_shift_mm": round(float(np.linalg.norm(d)) * 1e3, 3),
            "worst_residual_deg": round(worst, 4), "max_residual_deg": max_deg,
            "rejected": bool(worst > max_deg)}
    if worst > max_deg:
        return None, info
    return {**three, **{v: moved_camera(five[v], Q, d) for v in profiles}}, info


def gated_profiles(profile_cams: dict, front_camera, max_deg: float | None = PROFILE_GATE_DEG):
    """``(joined, angles)``: the profile views of ``profile_cams`` ({view: Camera}) whose camera
    is within ``max_deg`` degrees of ``front_camera`` turned by the view's nominal yaw
    (:data:`_PROFILE_YAW`), in ``profile_cams`` order, and {view: that angle (deg)} for every
    profile view. Views that are not profiles are ignored; ``max_deg`` None or 0 joins none."""
    from mitsuface.align_rigid import rotation_angle_deg, yawed_camera
    angles = {v: float(rotation_angle_deg(c.R, yawed_camera(front_camera, _PROFILE_YAW[v]).R))
              for v, c in profile_cams.items() if v in _PROFILE_YAW}
    joined = [v for v, d in angles.items() if max_deg and d <= max_deg]
    return joined, angles


def implausible_profile(view: str, camera, front_camera, max_deg: float = PROFILE_PLAUSIBLE_DEG):
    """The angle (degrees) between a profile view's ``camera`` and ``front_camera`` turned by the
    view's nominal yaw (:data:`_PROFILE_YAW`) when it exceeds ``max_deg``, else None (also for
    views that are not profiles or without a front camera)."""
    from mitsuface.align_rigid import rotation_angle_deg, yawed_camera
    if view not in _PROFILE_YAW or camera is None or front_camera is None:
        return None
    deg = rotation_angle_deg(camera.R, yawed_camera(front_camera, _PROFILE_YAW[view]).R)
    return deg if deg > max_deg else None


def _capture_images(capture: Path):
    """(image paths, intrinsics dict) of a capture: CAPTURE/capture/ or a folder of images."""
    folder = capture / "capture" if (capture / "capture").is_dir() else capture
    cams = folder / "cameras.json"
    if not folder.is_dir():
        raise InputError(f"'{capture}': capture folder not found")
    if not cams.is_file():
        raise InputError(f"'{cams}': cameras.json (intrinsics) is missing")
    try:
        intr = json.loads(cams.read_text())["views"]
    except (ValueError, KeyError) as exc:
        raise InputError(f"'{cams}': corrupt cameras.json ({exc})") from None
    imgs = sorted(p for p in folder.iterdir() if p.suffix.lower() in (".jpg", ".jpeg", ".png")
                  and not p.stem.endswith("_stereo"))
    if not imgs:
        raise InputError(f"'{folder}': no images (*.jpg, *.png)")
    return imgs, intr


#: ``mitsuface align --max-size``: the longest photo side (px) the alignment works at. Phone photos
#: (4000 px and more) are aligned from a copy downscaled to it (:func:`downscale_capture`); the
#: benchmarks align 1024-px photos (README: they gain over 512 px), so 2048 keeps what the
#: alignment can use while a 12-MP photo costs a quarter of its pixels.
MAX_PHOTO_SIZE = 2048


def downscale_capture(capture: Path, dst: Path, max_size: int = MAX_PHOTO_SIZE) -> Path:
    """The capture folder to align from: ``capture``'s own when no image (photos and
    ``<view>_stereo`` second images) is larger than ``max_size`` px on its longer side, else
    ``dst``, written once (atomically: ``dst.partial`` renamed) with every larger image resized by
    s = max_size / longer side (``cv2.INTER_AREA``, EXIF orientation applied, JPEG quality 95 or
    PNG as the source) and the others copied, and ``cameras.json`` with each resized view's
    intrinsics scaled (OpenCV pixel centres: f' = s f, c' = (c + 0.5) s − 0.5; width, height),
    plus ``"downscaled": {"from", "max_size", "factors": {name: s}}``. An existing ``dst`` (a
    resumed run) is used as it is. Images OpenCV cannot read are copied unchanged, so the
    alignment names them as usual."""
    import shutil
    import cv2
    capture, dst = Path(capture), Path(dst)
    if (dst / "cameras.json").is_file():
        return dst
    imgs, intr = _capture_images(capture)
    folder = imgs[0].parent
    every = sorted(p for p in folder.iterdir() if p.suffix.lower() in (".jpg", ".jpeg", ".png"))
    part = dst.with_name(dst.name + ".partial")
    shutil.rmtree(part, ignore_errors=True)
    part.mkdir(parents=True)
    cams = json.loads((folder / "cameras.json").read_text())
    factors = {}
    for p in every:  # one image in memory at a time
        im = cv2.imread(str(p), cv2.IMREAD_COLOR) if p.stat().st_size else None  # EXIF applied
        if im is None or max(im.shape[:2]) <= max_size:
            shutil.copy2(p, part / p.name)
            continue
        h, w = im.shape[:2]
        sc = max_size / max(h, w)
        size = (max(1, round(w * sc)), max(1, round(h * sc)))
        small = cv2.resize(im, size, interpolation=cv2.INTER_AREA)
        params = [cv2.IMWRITE_JPEG_QUALITY, 95] if p.suffix.lower() in (".jpg", ".jpeg") else []
        if not cv2.imwrite(str(part / p.name), np.ascontiguousarray(small), params):
            raise InputError(f"'{part / p.name}': could not write the downscaled image")
        sx, sy = size[0] / w, size[1] / h
        factors[p.stem] = round(sx, 6)
        c = cams.get("views", {}).get(p.stem)
        if c is not None:
            c.update(fx=c["fx"] * sx, fy=c["fy"] * sy, cx=(c["cx"] + 0.5) * sx - 0.5,
                     cy=(c["cy"] + 0.5) * sy - 0.5, width=size[0], height=size[1])
    if not factors:
        shutil.rmtree(part)
        return capture
    cams["downscaled"] = {"from": str(folder), "max_size": int(max_size), "factors": factors}
    (part / "cameras.json").write_text(json.dumps(cams, indent=1))
    part.rename(dst)
    return dst


def stereo_baseline(capture: Path) -> float | None:
    """The dual camera's baseline (metres) from ``cameras.json`` ``"stereo": {"baseline_m": B}``
    of a capture, or None when it has none; a malformed entry is an :class:`InputError`."""
    folder = capture / "capture" if (capture / "capture").is_dir() else capture
    cams = folder / "cameras.json"
    try:
        st = json.loads(cams.read_text()).get("stereo")
    except (OSError, ValueError):
        return None
    if st is None:
        return None
    b = st.get("baseline_m") if isinstance(st, dict) else None
    if not isinstance(b, (int, float)) or not 0.001 <= b <= 0.5:
        raise InputError(f"'{cams}': \"stereo\": {{\"baseline_m\": B}} must give B in metres "
                         f"(0.001..0.5), got {st!r}")
    return float(b)


#: Every view with a stereo pair gets its own stereo depth (view_cameras), also the profiles
#: placed from a pose prior; only the landmark-placed views enter the median head scale.
STEREO_DEPTH_ALL_VIEWS = True


def _metric_scale(out: Path, capture: Path, t, ident: dict, views, progress: bool) -> dict:
    """Step 4 of :func:`align_capture`: the metric scale s of :mod:`mitsuface.metric_scale` from
    every aligned view with a ``<view>_stereo`` image, applied to the run: ``identity.json``
    gets ``"scale": s`` (the fitted head is s × template shape, :func:`fitted_head`) and every
    pose t → s t, moved further along its face's ray to the depth that view's own stereo scale
    s_k shows where its cost curve counted (:func:`mitsuface.metric_scale.view_cameras`).
    Idempotent and resumable: s and the unscaled poses go to ``metric_scale.json`` first, the poses are rewritten from there, ``identity.json`` last.
    Without stereo images or baseline the run is left as it is (``"scale"`` absent)."""
    from mitsuface.camera import Camera
    from mitsuface.detect_landmarks import load_rgb8
    from mitsuface.metric_scale import estimate_stereo_scale, stereo_view, view_cameras
    if "scale" in ident:
        return ident
    folder = capture / "capture" if (capture / "capture").is_dir() else capture
    pending = out / "metric_scale.json"
    if pending.is_file():
        rec = json.loads(pending.read_text())
    else:
        pairs = {}
        for v in views:
            second = [p for p in folder.glob(f"{v}_stereo.*") if p.suffix.lower() in (".jpg", ".jpeg", ".png")]
            if second:
                pairs[v] = second[0]
        # s from the views placed by their landmarks (a profile placed from a pose prior has the
        # least reliable depth map: README, alignment) unless none has a pair; every counted view
        # gets its own depth (STEREO_DEPTH_ALL_VIEWS)
        lm_views = {v for v in pairs
                    if json.loads((out / "poses" / f"{v}.info.json").read_text()).get("source") == "landmarks"}
        if not STEREO_DEPTH_ALL_VIEWS and lm_views:
            pairs = {v: p for v, p in pairs.items() if v in lm_views}
        if not pairs:
            return ident
        baseline = stereo_baseline(capture)
        if baseline is None:
            msg = (f"'{folder / 'cameras.json'}': stereo images but no \"stereo\": "
                   "{\"baseline_m\": ...}; the head keeps the template prior's size")
            print(f"mitsuface: align: {msg}", file=sys.stderr)
            return ident
        import cv2
        wid = np.asarray(ident["identity"], np.float32)
        mesh = t.mesh.with_vertices(t.shape(identity=wid).astype(np.float32))
        poses = {v: (out / "poses" / f"{v}.json").read_text() for v in views}
        sv, built = [], []
        for v, p2 in pairs.items():
            info = json.loads((out / "poses" / f"{v}.info.json").read_text())
            cam = Camera.from_json(poses[v])
            segf = out / "segmentation" / f"{v}_photo.png"
            face = (cv2.imread(str(segf), cv2.IMREAD_UNCHANGED) > 0) if segf.is_file() else \
                np.ones((cam.height, cam.width), bool)
            try:
                sv.append(stereo_view(load_rgb8(info["image"]), load_rgb8(p2), mesh, cam, face, baseline))
                built.append(v)
            except InputError as exc:       # unreadable second image: the others go on
                print(f"mitsuface: align: {exc}; not used for the scale", file=sys.stderr)
            except ValueError as exc:       # e.g. not the main image's size
                print(f"mitsuface: align: '{p2}': {exc}; not used for the scale", file=sys.stderr)
        scale_from = [i for i, v in enumerate(built) if v in lm_views] if lm_views else None
        s, sinfo = (estimate_stereo_scale(sv, scale_from=scale_from) if sv
                    else (None, {"reason": "no usable stereo pair"}))
        for v, per in zip(built, sinfo.get("views", [])):
            if "skipped" in per:
                print(f"mitsuface: align: '{pairs[v]}': {per['skipped']}; not used for the scale",
                      file=sys.stderr)
        rec = {"scale": s, "baseline_m": baseline, "stereo_views": built,
               "unreadable": [v for v in pairs if v not in built], **sinfo,
               "unscaled_poses": {v: json.loads(c) for v, c in poses.items()}}
        _write_json_atomic(pending, rec)
    s = rec["scale"]
    if s is None:
        print(f"mitsuface: align: no metric scale ({rec.get('reason')}); the head keeps the "
              "template prior's size", file=sys.stderr)
    else:
        moved = {}
        for v, cam in view_cameras(rec).items():
            _write_json_atomic(out / "poses" / f"{v}.json", json.loads(cam.to_json()))
            plain = s * np.asarray(rec["unscaled_poses"][v]["t"], np.float64)
            moved[v] = round(float(1e3 * np.linalg.norm(cam.t - plain)), 2)
        if progress:
            own = ", ".join(f"{v} {mm:.1f} mm" for v, mm in moved.items() if mm > 0)
            n = len(rec.get("scale_used", rec.get("used", [])))
            print(f"mitsuface: align: metric scale {s:.4f} from {n} stereo pair(s)"
                  + (f"; own stereo depth moved {own}" if own else ""), file=sys.stderr)
        _write_json_atomic(pending, {**rec, "own_depth_moved_mm": moved})
    ident = {**ident, "scale": s, "scale_method": "mitsuface.metric_scale (dual-camera disparity)"}
    _write_json_atomic(out / "identity.json", ident)
    return ident


def _intrinsics_of(intr: dict, view: str, path: Path):
    if view not in intr:
        raise InputError(f"'{path}': no intrinsics for view '{view}' in cameras.json")
    c = intr[view]
    return np.array([[c["fx"], 0, c["cx"]], [0, c["fy"], c["cy"]], [0, 0, 1]], np.float64)


def _downsampled(camera, factor: int):
    from mitsuface.camera import Camera
    w, h = camera.width // factor, camera.height // factor
    s = w / camera.width
    K = camera.K.copy()
    K[0, 0] *= s
    K[1, 1] *= s
    K[0, 2] = (camera.cx + 0.5) * s - 0.5
    K[1, 2] = (camera.cy + 0.5) * s - 0.5
    return Camera(K, w, h, camera.R, camera.t)


def _segment_module():
    """mitsuface.segment_face if it exists yet (TODO: drop this guard once it has landed)."""
    try:
        from mitsuface import segment_face
        return segment_face
    except ImportError:
        return None


def _overlay(photo, lm, mask):
    """Photo with landmarks and the aligned render's silhouette outline (yellow)."""
    import cv2
    from mitsuface.detect_landmarks import draw_landmarks
    out = draw_landmarks(photo, lm) if lm is not None else photo.copy()
    contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    cv2.drawContours(out, contours, -1, (255, 230, 0), max(1, photo.shape[0] // 400), cv2.LINE_AA)
    return out


def _dense_targets(seg, t, mesh, photo, lm, cam, regions=None):
    """Photo region masks for :func:`~mitsuface.align_rigid.refine_poses_regions` at pose ``cam``:
    the photo segmented with the render's segmentation as prior (``segment_face``), lips and
    eyes re-found by colour (:func:`~mitsuface.align_rigid.region_targets`); ``regions`` keeps
    only those names. Used by :func:`align_capture` only."""
    from mitsuface.align_rigid import region_targets
    from mitsuface.synth import label_map
    render_seg = seg.truth_to_seg(label_map(t, mesh, cam), t.region_names)
    tg = region_targets(photo, seg.segment_face(photo, lm, prior=render_seg), render_seg)
    return {k: v for k, v in tg.items() if regions is None or k in regions}


def _align_dense(seg, t, w, views, rounds):
    """The dense stage of :func:`align_capture`: ``rounds`` × (photo regions at the current
    poses → :func:`~mitsuface.align_rigid.refine_poses_regions` of identity + all poses).
    views: {name: (photo, Landmarks, Camera)}. Returns (w, {name: Camera}, info)."""
    from mitsuface.align_rigid import refine_poses_regions
    names, cams, info = list(views), [views[v][2] for v in views], {"cost": []}
    for _ in range(rounds):
        mesh = t.mesh.with_vertices(t.shape(identity=w).astype(np.float32))
        tg = [_dense_targets(seg, t, mesh, views[v][0], views[v][1], c) for v, c in zip(names, cams)]
        w, cams, inf = refine_poses_regions(list(zip(tg, cams)), t, w)
        info["cost"].append(inf["cost"])
    return w, dict(zip(names, cams)), info


def align_capture(capture, out, template="makehuman", iters=0, refine="none", progress=True,
                  dense=True, max_size: int | None = MAX_PHOTO_SIZE, bundle: bool = True,
                  profile_gate_deg: float | None = PROFILE_GATE_DEG,
                  profile_regauge: bool = PROFILE_REGAUGE, head_fit: bool = True,
                  profile_replace: bool = PROFILE_REPLACE) -> dict:
    """§4.1 rigid alignment of every photo of a capture, then SH lighting over all views.

    Per view: MediaPipe landmarks and :func:`~mitsuface.align_rigid.initial_pose` (PnP on the
    template's stored landmark points); then one joint fit over all views with landmarks,
    :func:`~mitsuface.align_rigid.fit_identity_and_poses` (identity weights of the shared head +
    every pose); with ``dense`` (default) the landmark-free region alignment
    :func:`~mitsuface.align_rigid.refine_poses_regions` of that head and those poses to the
    photos' silhouette, nose, lips and eyes (:data:`~mitsuface.align_rigid.DENSE_ROUNDS` rounds of
    re-segmenting, :func:`_align_dense`; identity written to ``identity.json``), and of each
    profile view's prior pose to its silhouette and colour regions (head fixed); README for the
    numbers; with ``iters > 0`` the sliding refinement
    :func:`~mitsuface.align_rigid.refine_pose_sliding` on the fitted head (default off: on the
    benchmark it did not help); with ``refine="crossview"`` the cross-view texture sliding
    :func:`~mitsuface.align_rigid.refine_poses_crossview` of the fitted poses (the front photo's
    projected texture slides the other views, theirs slide the front; README for whether it
    helps); segmentation of the photo
    (``segment_face``) and of the aligned render (exact, from the template regions via
    ``truth_to_seg``) when :mod:`mitsuface.segment_face` exists. A view without a detectable
    face gets a pose prior when its name is ``left90``/``right90`` (the front view's pose with
    the head turned by the nominal ±90°, :func:`~mitsuface.align_rigid.yawed_camera`), and is
    skipped with a message otherwise; so does a profile whose landmark pose is implausible
    (:func:`implausible_profile`: more than :data:`PROFILE_PLAUSIBLE_DEG` from that prior; its
    landmarks stay out of the joint fit). Lighting: world-frame SH (:func:`estimate_sh`, linear
    least squares) over the aligned views, each view's head yaw derived from its estimated camera
    (:func:`~mitsuface.align_rigid.head_yaw_from_camera`: the phone stays in front while the head
    turns), on renders downsampled ×4, over the render's silhouette (eroded 2 px; and the photo's
    skin class when segmentation exists). Before the lighting, when the capture has dual-camera
    second images (``<view>_stereo.*`` and ``cameras.json`` ``"stereo": {"baseline_m": B}``),
    :func:`_metric_scale` gives the head and the cameras their metric scale
    (:mod:`mitsuface.metric_scale`; ``identity.json`` ``"scale"``, ``metric_scale.json``).
    Then, with ``bundle`` (default) and photos of at least :data:`ALIGN_BUNDLE_MIN_PX`,
    :func:`bundle_aligned` re-solves the front and ±45° cameras together by bundle adjustment on
    the cross-view flow, then again with the profiles that pass the gate ``profile_gate_deg``
    (:data:`PROFILE_GATE_DEG`; ``profile_regauge``: keeping the first bundle's front/±45° and
    carrying the profiles onto them, :data:`PROFILE_REGAUGE`; ``poses_landmarks/`` keeps the
    poses before it, ``bundle.json``
    its log; ``summary.json`` ``"bundle"`` says what it did or why it was skipped). After a
    bundle, with ``head_fit`` (default), :func:`mitsuface.structure_fit.fit_head_to_structure`
    moves the fitted head onto the bundle's triangulated structure, then (second pass,
    :data:`mitsuface.structure_fit.PASSES`) re-bundles the cameras on that head and fits it
    again to the structure they give (``head.ply`` / ``head.obj``, ``head_fit.json``;
    ``poses_bundle/`` keeps the first bundle's poses; the camera errors of ``mitsuface evaluate``
    are relative to that head; the later stages still start from the identity-fitted head). Photos larger than
    ``max_size`` px (longer side; None or 0: any size) are aligned from the downscaled copy
    :func:`downscale_capture` writes to ``out/capture/``; every later stage (``surrogate``,
    ``refine``) reads the photo named in ``poses/<view>.info.json``, that copy.

    Writes ``out/poses/<view>.json`` (Camera.to_json), ``identity.json``, ``landmarks/<view>.json``,
    ``segmentation/<view>_{photo,render}.png``, ``overlay/<view>.png``, ``lighting.json``,
    ``summary.json`` (``"step_seconds"``: wall seconds of the landmarks, the head and poses, the
    per-view segmentation, the metric scale, the bundle and the lighting; of this call only
    when it resumed). An unfinished run (``out/poses/`` but no ``summary.json``) is resumed:
    views whose pose file exists are not recomputed; a finished run, or any other non-empty
    folder, is never overwritten. Every file is written atomically. Returns the summary dict.
    """
    import cv2
    from tqdm import tqdm
    from mitsuface.align_rigid import (DENSE_ROUNDS, fit_identity_and_poses, head_yaw_from_camera,
                                       initial_pose, refine_pose_sliding, yawed_camera)
    from mitsuface.camera import Camera
    from mitsuface.detect_landmarks import detect_landmarks, load_rgb8
    from mitsuface.imageio import save_png_srgb8, srgb_decode
    from mitsuface.render import raycast
    from mitsuface.template import load_template
    if refine not in ("none", "crossview"):
        raise ValueError(f"align_capture(): refine must be 'none' or 'crossview', got {refine!r}")
    capture, out = Path(capture), Path(out)
    imgs, intr = _capture_images(capture)
    if (out / "summary.json").exists():
        raise InputError(f"--out '{out}': a finished run is already there (never overwritten)")
    if out.exists() and (not out.is_dir() or (any(out.iterdir()) and not (out / "poses").is_dir())):
        raise InputError(f"--out '{out}': exists and is not an alignment run (never overwritten)")
    for sub in ("poses", "landmarks", "segmentation", "overlay"):
        (out / sub).mkdir(parents=True, exist_ok=True)
    source = capture
    if max_size:
        capture = downscale_capture(capture, out / "capture", max_size)
        imgs, intr = _capture_images(capture)
    t0 = time.time()
    t = load_template(template)
    seg = _segment_module()
    views, messages, order = {}, [], sorted(imgs, key=lambda p: p.stem != "front")
    front_cam = None
    steps, t_step = {}, [time.time()]

    def step(name):   # seconds of each step, for summary.json "step_seconds"
        now = time.time()
        steps[name] = round(steps.get(name, 0.0) + now - t_step[0], 2)
        t_step[0] = now
    # 1. Landmarks and per-view PnP start; views whose pose file exists are resumed.
    todo = []
    for path in order:
        view = path.stem
        pose_file = out / "poses" / f"{view}.json"
        if pose_file.is_file():  # resumable
            views[view] = json.loads((out / "poses" / f"{view}.info.json").read_text())
            if view == "front":
                front_cam = Camera.from_json(pose_file.read_text())
            continue
        try:
            photo = load_rgb8(path)
        except InputError as exc:
            messages.append(f"{view}: {exc}")
            print(f"mitsuface: align: {exc}; skipped", file=sys.stderr)
            continue
        K = _intrinsics_of(intr, view, path)
        h, w = photo.shape[:2]
        lm = detect_landmarks(photo)
        cam0 = None
        if lm is not None:
            R, tv = initial_pose(lm, t, K)
            cam0 = Camera(K, w, h, R, tv)
        todo.append((path, photo, K, lm, cam0))
    # 1b. A profile whose landmarks put it far from the front pose turned by ±90° is a wrong
    # detection: it would enter the joint fit below; it gets the prior instead.
    front0 = next((c for p, _, _, _, c in todo if p.stem == "front"), None)
    implausible = {}
    for i, (path, photo, K, lm, cam0) in enumerate(todo):
        deg = implausible_profile(path.stem, cam0, front0)
        if deg is not None:
            implausible[path.stem] = deg
            todo[i] = (path, photo, K, None, None)
    step("landmarks")
    # 2. One head for all views: identity weights + every pose from all landmarks (L_BA).
    ident = json.loads((out / "identity.json").read_text()) if (out / "identity.json").is_file() else None
    fitted = {}
    lm_views = [v for v in todo if v[3] is not None]
    if lm_views and ident is None:
        wid, cams, binfo = fit_identity_and_poses([(v[3], v[4]) for v in lm_views], t)
        fitted = {v[0].stem: c for v, c in zip(lm_views, cams)}
        joint = {"identity_names": list(t.identity_names),
                 "identity": np.round(wid.astype(np.float64), 7).tolist(),
                 "views": [v[0].stem for v in lm_views], "method": "fit_identity_and_poses", **binfo}
        ident = dict(joint)
        if dense and seg is not None:
            # 2b. Dense, landmark-free: region outlines of that head onto the photos (L_reg).
            wid, fitted_dense, dinfo = _align_dense(
                seg, t, wid, {v[0].stem: (v[1], v[3], fitted[v[0].stem]) for v in lm_views},
                DENSE_ROUNDS)
            ident = {**joint, "identity": np.round(wid.astype(np.float64), 7).tolist(),
                     "method": "fit_identity_and_poses + refine_poses_regions",
                     "joint_identity": joint["identity"], "dense_cost": dinfo["cost"]}
        else:
            fitted_dense = {}
        _write_json_atomic(out / "identity.json", ident)
    else:
        fitted_dense = {}
    wid = np.asarray(ident["identity"], np.float32) if ident is not None else None
    mesh = t.mesh if wid is None else t.mesh.with_vertices(t.shape(identity=wid).astype(np.float32))
    crossview = {}
    if refine == "crossview" and fitted:
        from mitsuface.align_rigid import refine_poses_crossview
        start = dict(fitted, **fitted_dense)
        xv = {v[0].stem: (v[1], v[3], start[v[0].stem]) for v in lm_views if v[0].stem in fitted}
        cams_xv, crossview = refine_poses_crossview(xv, mesh, t.albedo)
        fitted_xv = dict(fitted, **cams_xv)
    else:
        fitted_xv = dict(fitted, **fitted_dense)
    if "front" in fitted_xv:
        front_cam = fitted_xv["front"]
    step("head_and_poses")
    # 3. Per view: optional sliding refinement on the fitted head, segmentation, overlay.
    for path, photo, K, lm, cam0 in tqdm(todo, desc="align", unit="view", disable=not progress):
        view = path.stem
        prior = None
        if lm is None:
            if view in _PROFILE_YAW and front_cam is not None:
                prior = yawed_camera(front_cam, _PROFILE_YAW[view])
                why = (f"its landmarks put the camera {implausible[view]:.0f}° from the front pose "
                       f"turned by {_PROFILE_YAW[view]:+.0f}° (a wrong detection)"
                       if view in implausible else "no face found")
                msg = f"'{path}': {why}; using the front pose turned by {_PROFILE_YAW[view]:+.0f}° as a prior"
            else:
                msg = f"'{path}': no face found; view skipped"
            messages.append(msg)
            print(f"mitsuface: align: {msg}", file=sys.stderr)
            if prior is None:
                continue
            if dense and seg is not None:
                # profile: the yawed prior aligned to the photo's silhouette (PROFILE_REGIONS)
                w0 = wid if wid is not None else np.zeros(len(t.identity_names), np.float32)
                prior, _ = profile_pose(seg, t, w0, photo, view, front_cam, segment=False)
        start_cam = prior if prior is not None else fitted_xv.get(view, cam0)
        if lm is not None and iters > 0:
            cam, sliding = refine_pose_sliding(photo, mesh, t.albedo, start_cam, iters=iters,
                                               photo_landmarks=lm)
        else:
            cam, sliding = start_cam, crossview.get(view, [])
        if view == "front":
            front_cam = cam
        mask = raycast(mesh, cam)["mask"]
        if lm is not None:
            _write_json_atomic(out / "landmarks" / f"{view}.json", {"image": str(path), **lm.to_dict()})
        if seg is not None:
            from mitsuface.synth import label_map
            render_seg = seg.truth_to_seg(label_map(t, mesh, cam), t.region_names)
            photo_seg = seg.segment_face(photo, lm, prior=render_seg)
            _write_png_atomic(out / "segmentation" / f"{view}_photo.png", photo_seg)
            _write_png_atomic(out / "segmentation" / f"{view}_render.png", render_seg)
        save_png_srgb8(out / "overlay" / f"{view}.png", _overlay(photo, lm, mask))
        rec = {"image": str(path), "source": "prior" if prior is not None else "landmarks",
               "head_yaw_deg": head_yaw_from_camera(cam),
               "initial": json.loads((cam0 or start_cam).to_json()),
               "joint_fit": json.loads(fitted[view].to_json()) if view in fitted else None,
               "sliding": sliding}
        if view in implausible:
            rec["rejected_landmarks_deg"] = round(implausible[view], 2)
        _write_json_atomic(out / "poses" / f"{view}.info.json", rec)
        _write_json_atomic(out / "poses" / f"{view}.json", json.loads(cam.to_json()))
        views[view] = rec
    if not views:
        raise InputError(f"'{capture}': no view could be aligned ({'; '.join(messages)})")

    step("views")
    # 4. Metric scale from the dual camera's second images (§3), when the capture has them.
    if ident is not None:
        ident = _metric_scale(out, capture, t, ident, sorted(views), progress)
        if ident.get("scale"):
            mesh = mesh.with_vertices((float(ident["scale"]) * mesh.vertices).astype(np.float32))

    step("metric_scale")
    # 5. Cross-view bundle adjustment of the front and ±45° cameras on that head.
    bundle = (bundle_aligned(out, capture, t, sorted(views), progress, profile_gate_deg=profile_gate_deg,
                             profile_regauge=profile_regauge, profile_replace=profile_replace)
              if bundle else {"skipped": "off"})
    step("bundle")
    # 6. The head moved onto the bundle's structure (§3 displacements D), the cameras kept.
    if head_fit and "skipped" not in bundle:
        from mitsuface.structure_fit import fit_head_to_structure
        head_info = fit_head_to_structure(out, capture, t, progress)
    else:
        head_info = {"skipped": "off" if not head_fit else "no bundle"}
    step("head_fit")

    if not (out / "lighting.json").is_file():
        light_views = []
        for view, rec in views.items():
            cam = Camera.from_json((out / "poses" / f"{view}.json").read_text())
            small = _downsampled(cam, ALIGN_LIGHT_DOWNSAMPLE)
            photo = srgb_decode(load_rgb8(rec["image"]).astype(np.float32) / 255.0)
            photo = cv2.resize(photo, (small.width, small.height), interpolation=cv2.INTER_AREA)
            mask = cv2.erode(raycast(mesh, small)["mask"].astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
            segf = out / "segmentation" / f"{view}_photo.png"
            if seg is not None and segf.is_file() and "skin" in seg.SEG_CLASSES:
                s = cv2.imread(str(segf), cv2.IMREAD_UNCHANGED)
                s = cv2.resize(s, (small.width, small.height), interpolation=cv2.INTER_NEAREST)
                if (mask & (s == seg.SEG_CLASSES.index("skin"))).sum() > 50:
                    mask &= s == seg.SEG_CLASSES.index("skin")
            if mask.any():
                light_views.append((photo.astype(np.float32), mask, small, rec["head_yaw_deg"]))
        from mitsuface.estimate_lighting import estimate_sh
        light = estimate_sh(light_views, mesh, t.albedo, iters=0, basis_spp=ALIGN_LIGHT_SPP)
        _write_json_atomic(out / "lighting.json", {
            "frame": "world = head frame of a view at head yaw 0; per view head-frame lighting = "
                     "sh_rotation(R_y(-head_yaw)) @ sh_world", "sh_world": light.coeffs.tolist(),
            "head_yaw_deg": {v: r["head_yaw_deg"] for v, r in views.items()},
            "method": f"estimate_sh linear, renders /{ALIGN_LIGHT_DOWNSAMPLE}, {ALIGN_LIGHT_SPP} spp"})
    step("lighting")
    summary = {"capture": str(source), "template": t.name, "views": sorted(views),
               "photos": str(capture), "max_size": max_size,
               "messages": messages, "segmentation": seg is not None,
               "metric_scale": ident.get("scale") if ident is not None else None,
               "stereo_depth_moved_mm": (json.loads((out / "metric_scale.json").read_text())
                                         .get("own_depth_moved_mm")
                                         if (out / "metric_scale.json").is_file() else None),
               "bundle": bundle if "skipped" in bundle else {
                   "views": bundle["bundled_views"], "change_from_landmarks": bundle["change_from_landmarks"],
                   "profile_gate": bundle.get("profile_gate")},
               "head_fit": head_info if "skipped" in head_info else {
                   "points": head_info["points"], "moved_mm": head_info["moved_mm"]},
               "seconds": round(time.time() - t0, 2), "step_seconds": steps}
    _write_json_atomic(out / "summary.json", summary)
    return summary


def _write_png_atomic(path: Path, labels: np.ndarray) -> None:
    import cv2
    tmp = path.with_name(path.stem + ".tmp.png")
    if not cv2.imwrite(str(tmp), np.asarray(labels, np.uint8)):
        raise InputError(f"'{path}': cannot write")
    os.replace(tmp, path)
