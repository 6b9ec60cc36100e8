"""Synthetic ground-truth captures: photo-like views of a subject with exact truth.

A subject is built from a template (MakeHuman by default, or ICT-FaceKit so that truth can come
from another model than the one being fitted):

* identity ``v = N₀ + N·w + d``: random identity weights ``w`` of the template basis plus a
  smooth **out-of-basis** displacement ``d`` along the normals (a few mm, a sum of Gaussian bumps
  on the face/head skin) so that the template cannot represent the subject exactly;
* albedo from the biophysical skin model of :mod:`mitsuface.synth_albedo` (melanin/haemoglobin,
  lips, brows, freckles, moles, stubble);
* lighting fixed in the *world* while the head turns between views (as in the paper's capture):
  ``sh`` (order-2 SH of a random sky+window environment), ``env`` (that HDR environment) or
  ``studio`` (key, fill and rim lobes). In the head frame the lighting is rotated by the head yaw;
* cameras: a phone held roughly in front (small pitch/roll/distance jitter); the head yaws by the
  view's nominal angle plus jitter. Truth extrinsics are the camera in the head frame;
* renders: Mitsuba path tracing (``path``, 2 bounces), composited over a plain or cluttered
  background, then a phone pipeline (exposure, white balance, blur, noise, tone curve, JPEG).

Everything is deterministic per seed. Layout written by :func:`synthesize`::

    DIR/capture/<view>.jpg  [<view>_stereo.jpg]  cameras.json (intrinsics only)  [depth_scan.ply]
    DIR/truth/mesh.ply mesh.obj albedo.exr albedo.png lighting.json [environment.exr]
              views.json (extrinsics, head yaw, phone parameters) labels_<view>.png labels.json
              landmarks.json landmarks_3d.json vertex_regions.npy weights.json displacement.npy
              albedo.json subject.json
"""
from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mitsuface.camera import Camera
from mitsuface.errors import InputError
from mitsuface.types import LightingSH, Mesh

#: Nominal head yaw per view (degrees; positive = the subject's left side faces the camera).
VIEW_YAW = {"front": 0.0, "left45": 45.0, "right45": -45.0, "left90": 90.0, "right90": -90.0}
DEFAULT_VIEWS = tuple(VIEW_YAW)
LIGHTINGS = ("sh", "env", "studio")
#: Vertical field of view of the simulated phone camera (≈ 26 mm-equivalent main camera).
PHONE_FOV_DEG = 30.0
STEREO_BASELINE_M = 0.012
DISPLACEMENT_MM = 4.0
#: RMS over the head of the identity-basis term of a random subject (metres).
IDENTITY_RMS_M = 0.007
ENV_HEIGHT = 64
BACKGROUND_LABEL = 255
#: Regions whose texels are "skin" for albedo evaluation (truth/albedo_mask.png).
SKIN_TEXEL_REGIONS = ("skin", "nose", "upper_lip", "lower_lip", "ears", "neck")


@dataclass(frozen=True)
class Subject:
    """vertices (V, 3) m; identity (K,) weights; displacement (V, 3) m; expression {name: w};
    albedo (H, W, 3) linear; uv_regions (H, W) int16 region id per texel (-1 = unused)."""
    mesh: Mesh
    identity: np.ndarray
    displacement: np.ndarray
    expression: dict
    albedo: np.ndarray
    albedo_truth: dict
    uv_regions: np.ndarray


def _rng(seed: int, stream: int) -> np.random.Generator:
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence([int(seed), 91000 + stream])))


# ------------------------------------------------------------------------------ subject
def identity_weights(template, seed: int, sigma: float = 0.35) -> np.ndarray:
    """(K,) identity weights ~ N(0, σ²) clipped to ±1, scaled so the basis term has an RMS of
    about IDENTITY_RMS_M over the head (the basis targets differ a lot in magnitude)."""
    rng = _rng(seed, 1)
    k = len(template.identity_names)
    w = np.clip(rng.normal(0.0, sigma, k), -1.0, 1.0)
    delta = np.tensordot(w, template.identity_basis, axes=1)
    rms = float(np.sqrt((delta ** 2).sum(1).mean()))
    target = IDENTITY_RMS_M * float(np.exp(rng.normal(0.0, 0.2)))
    return (w * (target / rms if rms > 0 else 0.0)).astype(np.float32)


def smooth_displacement(template, vertices: np.ndarray, seed: int,
                        amplitude_mm: float = DISPLACEMENT_MM) -> np.ndarray:
    """(V, 3) metres: a smooth out-of-basis field along the vertex normals.

    Sum of 12 Gaussian bumps (σ 15–35 mm) centred on random skin/nose/lip/ear vertices, signed
    random amplitudes, rescaled so that max |d| = ``amplitude_mm``. Zero on the eyes and mouth
    interior (rigid parts) and faded out within 16 mm of the eyeballs and 10 mm of the mouth
    interior, so lids stay on the eyes and lips on the teeth; tapered off towards the neck cut.
    """
    from mitsuface.scene import vertex_normals
    from mitsuface.template_landmarks import vertex_region_labels
    rng = _rng(seed, 2)
    lab = vertex_region_labels(template)
    rid = {n: i for i, n in enumerate(template.region_names)}
    soft = np.isin(lab, [rid[n] for n in ("skin", "nose", "upper_lip", "lower_lip", "ears",
                                          "brow_left", "brow_right", "scalp")])
    cand = np.nonzero(soft & (vertices[:, 2] > -0.02))[0]
    centres = vertices[rng.choice(cand, 12, replace=False)]
    sig = rng.uniform(0.015, 0.035, 12)
    amp = rng.uniform(0.4, 1.0, 12) * rng.choice([-1.0, 1.0], 12)
    d2 = ((vertices[:, None, :] - centres[None]) ** 2).sum(-1)
    s = (amp[None] * np.exp(-0.5 * d2 / sig[None] ** 2)).sum(1)
    ymin = float(vertices[:, 1].min())
    taper = np.clip((vertices[:, 1] - ymin) / 0.04, 0.0, 1.0)
    # Keep the lids on the eyeballs and the lips on the teeth: fade the field out near the
    # rigid parts (otherwise an inward bump on an eyelid exposes the unpainted eyeball).
    from scipy.spatial import cKDTree
    for names, r0, r1 in ((("eye_left", "eye_right"), 0.004, 0.016), (("mouth_interior",), 0.002, 0.010)):
        rigid = np.isin(lab, [rid[n] for n in names])
        if rigid.any():
            dist = cKDTree(vertices[rigid]).query(vertices)[0]
            taper = taper * np.clip((dist - r0) / (r1 - r0), 0.0, 1.0)
    s = s * soft * taper
    m = np.abs(s).max()
    s = s * (amplitude_mm * 1e-3 / m if m > 0 else 0.0)
    return (vertex_normals(vertices, template.mesh.faces) * s[:, None]).astype(np.float32)


def make_subject(template, seed: int, expression: dict | None = None, albedo_size: int = 1024):
    from mitsuface.synth_albedo import rasterize_uv_regions, skin_albedo
    w = identity_weights(template, seed)
    base = template.shape(identity=w)
    d = smooth_displacement(template, base, seed)
    neutral = base + d
    expr = dict(expression or {})
    unknown = [k for k in expr if k not in template.expression_names]
    if unknown:
        raise InputError(f"unknown expression(s) {', '.join(unknown)} for template '{template.name}'")
    v = neutral + (template.shape(expression=expr) - template.mesh.vertices if expr else 0.0)
    regions = rasterize_uv_regions(template.mesh, template.region, albedo_size)
    albedo, atruth = skin_albedo(regions, template.region_names, seed)
    # Eyeballs: keep the template's painted sclera/iris (their UV islands are too small for the
    # procedural painter to place an iris reliably).
    eyes = np.isin(regions, [template.region_id("eye_left"), template.region_id("eye_right")])
    if template.albedo.shape[:2] == albedo.shape[:2]:
        albedo[eyes] = template.albedo[eyes]
        atruth = dict(atruth, eyes="template default albedo")
    return Subject(template.mesh.with_vertices(v.astype(np.float32)), w, d, expr,
                   albedo.astype(np.float32), atruth, regions)


# ------------------------------------------------------------------------------ lighting
def _lobe(d, axis, sharp, rgb):
    a = np.asarray(axis, np.float64)
    a = a / np.linalg.norm(a)
    return np.exp(sharp * (d @ a - 1.0))[..., None] * np.asarray(rgb)


def world_environment(kind: str, seed: int, height: int = ENV_HEIGHT) -> np.ndarray:
    """(H, 2H, 3) float32 world radiance for ``kind`` in :data:`LIGHTINGS` (random per seed)."""
    from mitsuface.envmap import envmap_directions
    if kind not in LIGHTINGS:
        raise InputError(f"unknown lighting '{kind}': expected one of {', '.join(LIGHTINGS)}")
    rng = _rng(seed, 3)
    d = envmap_directions(height)
    y = d[..., 1]
    if kind == "studio":
        env = np.full(d.shape, 0.08) + _lobe(d, [-0.7, 0.4, 0.6], 30, [8.0, 7.6, 7.0])
        env += _lobe(d, [0.8, 0.1, 0.6], 12, [1.2, 1.25, 1.3])
        env += _lobe(d, [0.2, 0.5, -0.8], 40, [5.0, 5.0, 5.2])
        return env.astype(np.float32)
    sky = np.array([0.5, 0.62, 0.85]) * rng.uniform(0.7, 1.3) * (0.35 + 0.45 * np.clip(y, 0, 1))[..., None]
    ground = np.array([0.24, 0.19, 0.14]) * rng.uniform(0.6, 1.4) * (0.6 + 0.4 * np.clip(-y, 0, 1))[..., None]
    env = np.where((y >= 0)[..., None], sky, ground)
    az = rng.uniform(-np.pi / 2, np.pi / 2)          # window in front half of the room
    el = rng.uniform(0.1, 0.7)
    axis = [np.sin(az) * np.cos(el), np.sin(el), np.cos(az) * np.cos(el)]
    warm = rng.uniform(0.0, 1.0)
    rgb = np.array([9.0, 7.5 + 1.0 * (1 - warm), 5.0 + 3.0 * (1 - warm)]) * rng.uniform(0.6, 1.2)
    env = env + _lobe(d, axis, rng.uniform(20, 60), rgb)
    return env.astype(np.float32)


def rotate_environment_yaw(env: np.ndarray, head_yaw_deg: float) -> np.ndarray:
    """World lat-long radiance seen in the frame of a head turned by ``head_yaw_deg``.

    Head → world is ``G = R_y(-yaw)``; the head-frame radiance is ``L_h(ω) = L_w(G ω)``,
    resampled with linear interpolation along the (periodic) columns.
    """
    from mitsuface.envmap import direction_to_pixel, envmap_directions
    h, w = env.shape[:2]
    d = envmap_directions(h).reshape(-1, 3)
    a = np.radians(-head_yaw_deg)
    G = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    px = direction_to_pixel(d @ G.T, h)          # (N, 2) continuous (row, col)
    col = px[:, 1]
    c0 = np.floor(col).astype(np.int64)
    f = (col - c0)[:, None]
    rows = np.repeat(np.arange(h), w)
    out = (1 - f) * env[rows, c0 % w] + f * env[rows, (c0 + 1) % w]
    return out.reshape(h, w, 3).astype(np.float32)


def head_lighting(kind: str, world_env: np.ndarray, head_yaw_deg: float):
    """Lighting argument for :func:`mitsuface.render.render` in the head frame of one view."""
    from mitsuface import sh
    env = rotate_environment_yaw(world_env, head_yaw_deg)
    if kind == "sh":
        return LightingSH(sh.envmap_to_sh(env).astype(np.float32))
    return env


# ------------------------------------------------------------------------------ cameras
def view_camera(view: str, seed: int, size: int):
    """(head yaw in degrees, truth :class:`Camera` in the head frame) of ``view``."""
    rng = _rng(seed, 10 + DEFAULT_VIEWS.index(view))
    yaw = VIEW_YAW[view] + rng.uniform(-3, 3)
    pitch = rng.uniform(-4, 4)
    roll = np.radians(rng.uniform(-2.5, 2.5))
    dist = rng.uniform(0.50, 0.62)
    target = np.array([0.0, 0.0, 0.03]) + rng.uniform(-0.008, 0.008, 3)
    cam = Camera.orbit(yaw, pitch, dist, target=target, fov_deg=PHONE_FOV_DEG, width=size,
                       height=size)
    Rz = np.array([[np.cos(roll), -np.sin(roll), 0], [np.sin(roll), np.cos(roll), 0], [0, 0, 1]])
    # roll about the optical axis: R' = Rz R, centre unchanged → t' = Rz t
    cam = Camera(cam.K, cam.width, cam.height, Rz @ cam.R, Rz @ cam.t)
    return float(yaw), cam


def stereo_camera(cam: Camera, baseline: float = STEREO_BASELINE_M) -> Camera:
    """The second camera of a dual camera: shifted ``baseline`` metres along the camera +x."""
    return Camera(cam.K, cam.width, cam.height, cam.R, cam.t - np.array([baseline, 0.0, 0.0]))


# ------------------------------------------------------------------------------ images
def background(kind: str, seed: int, size: int) -> np.ndarray:
    """(size, size, 3) linear RGB: ``plain`` (a lit wall) or ``cluttered`` (blurred shapes)."""
    import cv2
    rng = _rng(seed, 4)
    yy = np.linspace(0, 1, size)[:, None, None]
    base = np.array(rng.uniform(0.15, 0.45, 3)) * (0.8 + 0.4 * (1 - yy))
    img = np.broadcast_to(base, (size, size, 3)).astype(np.float32).copy()
    if kind == "cluttered":
        for _ in range(40):
            c = tuple(float(x) for x in rng.uniform(0.02, 0.8, 3))
            x0, y0 = rng.integers(0, size, 2)
            if rng.uniform() < 0.5:
                w, h = rng.integers(size // 20, size // 3, 2)
                cv2.rectangle(img, (int(x0), int(y0)), (int(x0 + w), int(y0 + h)), c, -1)
            else:
                cv2.circle(img, (int(x0), int(y0)), int(rng.integers(size // 40, size // 8)), c, -1)
        img = cv2.GaussianBlur(img, (0, 0), size / 300.0)
    return img


def coverage(mesh: Mesh, cam: Camera, factor: int = 2) -> np.ndarray:
    """(H, W) float32 fraction of each pixel covered by the mesh (``factor``² ray samples on a
    regular sub-pixel grid; only the hit mask is computed)."""
    from mitsuface.backend import mitsuba
    from mitsuface.scene import build_geometry_scene
    mi = mitsuba()
    sub = (np.arange(factor) + 0.5) / factor - 0.5            # sub-pixel offsets, px
    rows = (np.arange(cam.height)[:, None] + sub[None, :]).ravel()
    cols = (np.arange(cam.width)[:, None] + sub[None, :]).ravel()
    vv, uu = np.meshgrid(rows, cols, indexing="ij")           # (H·f, W·f)
    px = np.stack([uu.ravel(), vv.ravel()], axis=1)
    o, d = cam.pixel_rays(px)
    ray = mi.Ray3f(mi.Point3f(o.T.astype(np.float32)), mi.Vector3f(d.T.astype(np.float32)))
    hit = np.array(build_geometry_scene(mesh).ray_test(ray, coherent=True), dtype=np.float32)
    return hit.reshape(cam.height, factor, cam.width, factor).mean(axis=(1, 3))


def label_map(template, mesh: Mesh, cam: Camera) -> np.ndarray:
    """(H, W) uint8 region id per pixel centre (:data:`BACKGROUND_LABEL` = background)."""
    from mitsuface.render import raycast
    fid = raycast(mesh, cam)["face_id"]
    out = np.full(fid.shape, BACKGROUND_LABEL, np.uint8)
    hit = fid >= 0
    out[hit] = template.region[fid[hit]].astype(np.uint8)
    return out


def landmark_views(mesh: Mesh, cam: Camera, vertex_ids: np.ndarray, tol_m: float = 1e-3,
                   min_cos: float = 0.25):
    """2-D landmarks (L, 2) px and visibility (L,) bool.

    Visible: inside the image, the ray through the projection first hits the surface within
    ``tol_m`` of the landmark (not occluded), and the surface faces the camera (cosine between
    the vertex normal and the view ray > ``min_cos``): a landmark on a silhouette, where a
    sub-pixel shift decides between the head and the background, is not reported as visible.
    """
    from mitsuface.backend import mitsuba
    from mitsuface.scene import build_geometry_scene, vertex_normals
    mi = mitsuba()
    p3 = mesh.vertices[vertex_ids].astype(np.float64)
    uv = cam.project(p3)
    o, d = cam.pixel_rays(uv)
    facing = -(vertex_normals(mesh.vertices, mesh.faces)[vertex_ids] * d).sum(1) > min_cos
    scene = build_geometry_scene(mesh)
    # A landmark is a mesh vertex, and a ray exactly through a vertex may slip between the
    # triangles around it: also cast rays 0.05 px around it and keep the hit nearest the vertex.
    best = np.full(len(p3), np.inf)
    for off in ((0, 0), (0.05, 0), (-0.05, 0), (0, 0.05), (0, -0.05)):
        oo, dd = cam.pixel_rays(uv + np.asarray(off))
        ray = mi.Ray3f(mi.Point3f(oo.T.astype(np.float32)), mi.Vector3f(dd.T.astype(np.float32)))
        t = np.array(scene.ray_intersect_preliminary(ray).t, dtype=np.float64)
        hit = oo + np.where(np.isfinite(t), t, 0)[:, None] * dd
        best = np.minimum(best, np.where(np.isfinite(t), np.linalg.norm(hit - p3, axis=1), np.inf))
    t = best
    inside = (uv[:, 0] >= -0.5) & (uv[:, 0] <= cam.width - 0.5) & (uv[:, 1] >= -0.5) & \
        (uv[:, 1] <= cam.height - 0.5)
    vis = (best < tol_m) & inside & facing
    return uv, vis


def depth_scan(mesh: Mesh, seed: int, width: int = 160, height: int = 120) -> np.ndarray:
    """A rough front TrueDepth-like scan: (N, 3) points, metres, in the front camera frame
    (OpenCV axes). Low resolution, depth noise growing with depth², holes, grazing dropped."""
    import cv2
    from mitsuface.render import raycast
    from mitsuface.scene import vertex_normals
    rng = _rng(seed, 5)
    cam = Camera.orbit(rng.uniform(-2, 2), rng.uniform(-2, 2), 0.35, target=(0, 0, 0.03),
                       fov_deg=45.0, width=width, height=height)
    rc = raycast(mesh, cam)
    mask = rc["mask"].copy()
    fid = np.where(mask, rc["face_id"], 0)
    n = vertex_normals(mesh.vertices, mesh.faces)
    fn = n[mesh.faces[fid]].mean(-2)
    o, d = cam.pixel_rays()
    cosang = -(fn.reshape(-1, 3) * d).sum(1).reshape(height, width)
    mask &= cosang > 0.3
    holes = cv2.GaussianBlur(rng.uniform(size=(height, width)).astype(np.float32), (0, 0), 3)
    mask &= holes < np.quantile(holes, 0.88)
    pts = rc["position"][mask].astype(np.float64)
    pc = cam.to_camera(pts)
    z = pc[:, 2]
    sig = 0.0008 + 0.004 * z ** 2
    z_noisy = z + rng.normal(0, 1, len(z)) * sig
    pc = pc * (z_noisy / z)[:, None]
    return pc.astype(np.float32), cam


# ------------------------------------------------------------------------------ files
def _json(path: Path, obj) -> None:
    path.write_text(json.dumps(obj, indent=1, sort_keys=True) + "\n")


def _write_ply_points(path: Path, pts: np.ndarray) -> None:
    header = (f"ply\nformat binary_little_endian 1.0\nelement vertex {len(pts)}\n"
              "property float x\nproperty float y\nproperty float z\nend_header\n")
    path.write_bytes(header.encode() + pts.astype("<f4").tobytes())


def write_mesh_files(mesh: Mesh, folder: Path, stem: str = "mesh") -> None:
    """``<stem>.ply`` (welded positions and faces, binary, metres) and ``<stem>.obj`` with UVs."""
    v, f = mesh.vertices.astype("<f4"), mesh.faces.astype("<i4")
    header = (f"ply\nformat binary_little_endian 1.0\nelement vertex {len(v)}\n"
              "property float x\nproperty float y\nproperty float z\n"
              f"element face {len(f)}\nproperty list uchar int vertex_indices\nend_header\n")
    face = np.empty(len(f), dtype=[("n", "u1"), ("i", "<i4", (3,))])
    face["n"], face["i"] = 3, f
    (folder / f"{stem}.ply").write_bytes(header.encode() + v.tobytes() + face.tobytes())
    lines = ["# mitsuface synthetic subject (metres, +Y up, face along +Z)"]
    lines += [f"v {a:.7f} {b:.7f} {c:.7f}" for a, b, c in mesh.vertices]
    lines += [f"vt {a:.7f} {b:.7f}" for a, b in mesh.uv]
    ff, ft = mesh.faces + 1, mesh.face_uv + 1
    lines += [f"f {a}/{p} {b}/{q} {c}/{r}" for (a, b, c), (p, q, r) in zip(ff, ft)]
    (folder / f"{stem}.obj").write_text("\n".join(lines) + "\n")


def parse_views(text: str) -> tuple:
    views = tuple(v.strip() for v in text.split(",") if v.strip())
    if not views:
        raise InputError("--views: expected a comma-separated list, e.g. front,left45")
    bad = [v for v in views if v not in VIEW_YAW]
    if bad:
        raise InputError(f"--views: unknown view(s) {', '.join(bad)}; known: {', '.join(VIEW_YAW)}")
    if len(set(views)) != len(views):
        raise InputError(f"--views: repeated view in '{text}'")
    return views


def synthesize(seed: int, out, template="makehuman", views=DEFAULT_VIEWS, lighting="env",
               expression=None, stereo=False, with_depth_scan=False, size=1024, spp=96,
               backdrop="plain", albedo_size=1024, progress=True) -> Path:
    """Write one synthetic capture and its truth to ``out`` (see the module docstring).

    The folder is built in a temporary sibling and renamed into place at the end, so a failed
    or interrupted run never leaves a half-written capture; an existing non-empty ``out`` is an
    error (never overwritten). Returns ``out``.
    """
    from tqdm import tqdm
    from mitsuface.imageio import save_exr, save_png
    from mitsuface.phone_camera import encode_jpeg, phone_photo
    from mitsuface.render import render
    from mitsuface.template import load_template
    from mitsuface.template_landmarks import anatomical_landmarks, vertex_region_labels
    out = Path(out)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise InputError(f"--out '{out}': already exists and is not empty (never overwritten)")
    if lighting not in LIGHTINGS:
        raise InputError(f"--lighting '{lighting}': expected one of {', '.join(LIGHTINGS)}")
    if backdrop not in ("plain", "cluttered"):
        raise InputError(f"--background '{backdrop}': expected plain or cluttered")
    if not 32 <= size <= 4096:
        raise InputError(f"--size {size}: expected 32..4096 pixels")
    views = tuple(views)
    for v in views:
        if v not in VIEW_YAW:
            raise InputError(f"unknown view '{v}'; known: {', '.join(VIEW_YAW)}")
    t = load_template(template) if isinstance(template, str) else template
    subject = make_subject(t, seed, expression, albedo_size)
    lm = anatomical_landmarks(t)
    lm_ids = np.array(list(lm.values()), np.int64)
    env = world_environment(lighting, seed)

    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    try:
        cap, tru = tmp / "capture", tmp / "truth"
        cap.mkdir()
        tru.mkdir()
        cams_json, views_json, lm_views = {}, {}, {}
        steps = [(v, s) for v in views for s in ((False, True) if stereo else (False,))]
        bar = tqdm(steps, desc=f"synth seed {seed}", unit="img", disable=not progress)
        for view, second in bar:
            yaw, cam = view_camera(view, seed, size)
            if second:
                cam = stereo_camera(cam)
            light = head_lighting(lighting, env, yaw)
            img = render(subject.mesh, subject.albedo, cam, light, spp=spp, seed=seed)
            alpha = coverage(subject.mesh, cam)[..., None]
            bg = background(backdrop, seed * 31 + DEFAULT_VIEWS.index(view), size)
            comp = alpha * img + (1 - alpha) * bg
            shot = seed * 100 + DEFAULT_VIEWS.index(view) * 2 + int(second)
            photo, pparams = phone_photo(comp.astype(np.float32), shot)
            name = f"{view}_stereo" if second else view
            (cap / f"{name}.jpg").write_bytes(encode_jpeg(photo, quality=92))
            cams_json[name] = {"width": size, "height": size, "fx": cam.fx, "fy": cam.fy,
                               "cx": cam.cx, "cy": cam.cy,
                               "focal_mm_35mm_equiv": 36.0 * cam.fx / size}
            views_json[name] = {"head_yaw_deg": yaw, "camera": cam.to_json(), "phone": pparams}
            if not second:
                labels = label_map(t, subject.mesh, cam)
                import cv2
                cv2.imwrite(str(tru / f"labels_{view}.png"), labels)
                uv, vis = landmark_views(subject.mesh, cam, lm_ids)
                lm_views[view] = {"xy": np.round(uv, 4).tolist(), "visible": vis.tolist()}
        cams_doc = {"convention": "OpenCV pixels (top-left pixel centre at 0,0)", "views": cams_json}
        if stereo:
            cams_doc["stereo"] = {"baseline_m": STEREO_BASELINE_M,
                                  "second": "<view>_stereo: the main camera shifted by baseline_m "
                                            "along its +x axis (same intrinsics and orientation)"}
        _json(cap / "cameras.json", cams_doc)
        if with_depth_scan:
            pts, dcam = depth_scan(subject.mesh, seed)
            _write_ply_points(cap / "depth_scan.ply", pts)
            views_json["depth_scan"] = {"camera": dcam.to_json(),
                                        "frame": "points in this camera's OpenCV frame"}
        _json(tru / "views.json", views_json)
        write_mesh_files(subject.mesh, tru)
        save_exr(tru / "albedo.exr", subject.albedo)
        save_png(tru / "albedo.png", subject.albedo)
        skin_ids = [t.region_id(n) for n in SKIN_TEXEL_REGIONS]
        mask = np.isin(subject.uv_regions, skin_ids).astype(np.uint8) * 255
        import cv2
        cv2.imwrite(str(tru / "albedo_mask.png"), mask)
        light_json = {"kind": lighting, "frame": "world (head frame of the front view at yaw 0)",
                      "head_turns": "head-frame lighting = world lighting rotated by R_y(-yaw)"}
        if lighting == "sh":
            from mitsuface import sh
            light_json["sh_world"] = np.round(sh.envmap_to_sh(env), 7).tolist()
        else:
            save_exr(tru / "environment.exr", env)
            light_json["environment"] = "environment.exr"
        _json(tru / "lighting.json", light_json)
        import cv2
        legend = {str(i): n for i, n in enumerate(t.region_names)}
        legend[str(BACKGROUND_LABEL)] = "background"
        _json(tru / "labels.json", legend)
        _json(tru / "landmarks.json", {"names": list(lm), "vertex_ids": lm_ids.tolist(),
                                       "views": lm_views})
        _json(tru / "landmarks_3d.json",
              np.round(subject.mesh.vertices[lm_ids].astype(np.float64), 7).tolist())
        np.save(tru / "vertex_regions.npy", vertex_region_labels(t).astype(np.int16))
        np.save(tru / "displacement.npy", subject.displacement)
        _json(tru / "weights.json", {"identity_names": list(t.identity_names),
                                     "identity": np.round(subject.identity.astype(np.float64), 7).tolist(),
                                     "expression": subject.expression})
        _json(tru / "albedo.json", subject.albedo_truth)
        _json(tru / "subject.json", {"seed": seed, "template": t.name, "views": list(views),
                                     "lighting": lighting, "background": backdrop, "size": size,
                                     "spp": spp, "stereo": stereo, "depth_scan": with_depth_scan,
                                     "displacement_max_mm": DISPLACEMENT_MM})
        if out.exists():
            out.rmdir()
        os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out


def truth_digest(folder) -> dict:
    """sha256 of every file under ``folder/truth`` (to check byte-identical reruns)."""
    root = Path(folder) / "truth"
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(root.iterdir())}
