"""Forward renders and ray-cast AOVs of a textured head (Mitsuba 3, ``llvm_ad_rgb``).

``render`` loads the matching ``scenes/head_*.xml`` through :mod:`mitsuface.scene` and path
traces it (``path``, max_depth 3: direct light plus one diffuse bounce). ``raycast`` intersects
rays through the OpenCV pixel centres (:mod:`mitsuface.camera`) with the mesh
(``scene.ray_intersect_preliminary``) and returns per-pixel face id, barycentrics, position,
depth and mask.

Gradients w.r.t. vertex positions (``head.vertex_positions``), measured on a 198-triangle
textured UV sphere against central finite differences (tests/test_render.py, docs/gradients.md):
``prb_projective`` and ``direct_projective`` (``sppi=0``) agree with FD (image cosine 0.985–0.99,
error of the summed derivative 9–23 %); ``prb``, ``direct`` and ``path`` miss the silhouette and
UV-seam boundary terms (cosine 0.81 when a silhouette and the seam are in view, summed
derivative off by 43–56 %). Mitsuba issue #1648 (UV seams breaking prb_projective) was not
reproduced for primary visibility. Default: :data:`GRADIENT_INTEGRATOR` = ``prb_projective``.
"""
from __future__ import annotations

import numpy as np

from mitsuface.backend import mitsuba
from mitsuface.camera import Camera
from mitsuface.scene import build_geometry_scene, build_head_scene, make_integrator
from mitsuface.types import Mesh

#: Integrator for differentiable renders w.r.t. vertex positions (see docs/gradients.md).
GRADIENT_INTEGRATOR = "prb_projective"


def render(mesh: Mesh, albedo: np.ndarray, camera: Camera, lighting="ambient", spp: int = 64,
           seed: int = 0, integrator: str = "path", max_depth: int = 3) -> np.ndarray:
    """Render ``mesh`` with ``albedo`` seen by ``camera`` under ``lighting``.

    mesh:     :class:`Mesh`, world space, metres.
    albedo:   (H, W, 3) float32 linear RGB, top row first (OBJ UV convention).
    camera:   :class:`Camera` (OpenCV convention, fx == fy).
    lighting: "ambient" | :class:`LightingSH` | path to an HDR EXR | (H, W, 3) lat-long radiance.
    Returns (camera.height, camera.width, 3) float32 linear RGB. Same seed → identical bytes.
    """
    mi = mitsuba()
    scene = build_head_scene(mesh, albedo, camera, lighting, spp=spp, max_depth=max_depth)
    integ = None if integrator == "path" and max_depth == 3 else make_integrator(integrator, max_depth)
    img = mi.render(scene, seed=seed, spp=spp, integrator=integ)
    return np.array(img, dtype=np.float32)[..., :3]


def raycast(mesh: Mesh, camera: Camera) -> dict:
    """Ray-cast AOVs through the pixel centres (OpenCV convention), no sampling noise.

    Returns a dict of (H, W[, k]) arrays:
      ``mask`` bool (ray hit the mesh); ``face_id`` int32 index into ``mesh.faces`` (-1 = miss);
      ``bary`` float32 (H, W, 3) weights of the face's three corners (sum 1);
      ``position`` float32 (H, W, 3) world metres (NaN on miss);
      ``depth`` float32 camera-frame z (OpenCV, metres; inf on miss).
    """
    mi = mitsuba()
    scene = build_geometry_scene(mesh)
    o, d = camera.pixel_rays()
    ray = mi.Ray3f(mi.Point3f(o.T.astype(np.float32)), mi.Vector3f(d.T.astype(np.float32)))
    pi = scene.ray_intersect_preliminary(ray, coherent=True)
    h, w = camera.height, camera.width
    mask = np.array(pi.is_valid()).reshape(h, w)
    with np.errstate(invalid="ignore", over="ignore"):  # missed rays carry NaN/inf prim_uv
        b1, b2 = (np.nan_to_num(np.array(c, dtype=np.float64), nan=0.0, posinf=0.0, neginf=0.0)
                  for c in pi.prim_uv)
    prim = np.array(pi.prim_index).astype(np.int64)
    t = np.array(pi.t, dtype=np.float64)
    p = o + np.where(np.isfinite(t), t, 0)[:, None] * d
    face_id = np.where(mask.ravel(), prim, -1).astype(np.int32).reshape(h, w)
    hit = mask.ravel()
    b1, b2 = np.where(hit, b1, 0.0), np.where(hit, b2, 0.0)  # misses carry garbage
    bary = np.stack([1 - b1 - b2, b1, b2], axis=1).astype(np.float32).reshape(h, w, 3)
    pos = np.where(mask.ravel()[:, None], p, np.nan).reshape(h, w, 3)
    depth = np.where(mask, camera.to_camera(np.nan_to_num(pos.reshape(-1, 3)))[:, 2].reshape(h, w), np.inf)
    bary[~mask] = 0
    return {"mask": mask, "face_id": face_id, "bary": bary,
            "position": pos.astype(np.float32), "depth": depth.astype(np.float32)}


def raycast_pixels(mesh: Mesh, camera: Camera, pixels: np.ndarray) -> dict:
    """Ray-cast the rays through sub-pixel positions ``pixels`` (N, 2) (OpenCV pixels, u, v).

    Returns a dict of (N, ...) arrays: ``mask`` bool, ``face_id`` int32 (-1 = miss),
    ``bary`` float64 (N, 3) corner weights (sum 1), ``position`` float64 (N, 3) world metres
    (NaN on miss). Same intersection as :func:`raycast`, at arbitrary pixel positions.
    """
    mi = mitsuba()
    scene = build_geometry_scene(mesh)
    o, d = camera.pixel_rays(np.asarray(pixels, np.float64))
    ray = mi.Ray3f(mi.Point3f(o.T.astype(np.float32)), mi.Vector3f(d.T.astype(np.float32)))
    pi = scene.ray_intersect_preliminary(ray, coherent=False)
    mask = np.array(pi.is_valid()).astype(bool).reshape(-1)
    with np.errstate(invalid="ignore", over="ignore"):  # missed rays carry NaN/inf prim_uv
        b1, b2 = (np.nan_to_num(np.array(c, dtype=np.float64), nan=0.0, posinf=0.0, neginf=0.0)
                  for c in pi.prim_uv)
    face_id = np.where(mask, np.array(pi.prim_index).astype(np.int64), -1).astype(np.int32)
    bary = np.where(mask[:, None], np.stack([1 - b1 - b2, b1, b2], axis=1), 0.0)
    f = mesh.faces[np.maximum(face_id, 0)]
    pos = np.einsum("nk,nkj->nj", bary, mesh.vertices.astype(np.float64)[f])
    pos[~mask] = np.nan
    return {"mask": mask, "face_id": face_id, "bary": bary, "position": pos}
