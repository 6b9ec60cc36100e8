"""§4.2 "Warping and Projection", last step: photon mapping of an image into a surrogate texture.

The warped photo I^W is projected into the texture T of the current geometry with the photon
mapping of Lin et al. 2022 as the paper uses it:

1. **Photons.** Every pixel centre of I^W is ray-cast onto the mesh (:func:`mitsuface.render.raycast`).
   A hit stores a photon: its 3-D surface point x_j (world, metres), colour c_j = I^W(pixel) and
   specular-falloff weight s_j = max(0, -n_j·r_j)^p, with n_j the unit (interpolated vertex)
   normal at the hit and r_j the unit ray direction from the camera to the surface. ``p = 0`` is
   the "no falloff" ablation (s_j = 1).
2. **Texels.** The mesh is rasterized in UV space (:func:`uv_rasterize`): every texel centre
   covered by a UV triangle (or within :data:`GUTTER_TEXELS` of one, so bilinear lookups at UV
   island borders read photo colour) gets its face, barycentrics and hence its 3-D point X_t.
3. **Visibility.** A texel may gather only if X_t is seen by the camera: the ray from the camera
   through X_t's projection hits the same face or a point within :data:`VISIBILITY_TOL_M` of X_t.
4. **Gather.** Neighbours are searched in **3-D surface space** (cKDTree over x_j), not in UV
   space: UV neighbours across seams are wrong, 3-D neighbours are not. A visible texel gathers
   its k nearest photons within ``max_dist_px`` pixel footprints, with weights

       w_tj = exp(-|X_t - x_j|² / (2 σ_t²)) · s_j,     σ_t = z_t / f   (pixel footprint, metres)

   and blends them with the previous texture T_prev through a prior weight ε₀ per unit of
   kernel weight K_t = Σ_j exp(-|X_t - x_j|² / (2 σ_t²)):

       T(t) = (Σ_j w_tj c_j + ε₀ K_t T_prev(t)) / (Σ_j w_tj + ε₀ K_t),
       coverage(t) = Σ_j w_tj / (Σ_j w_tj + ε₀ K_t)  =  s̄_t / (s̄_t + ε₀),

   s̄_t the kernel-weighted mean falloff of the texel's photons. A plain normalised average
   would cancel any falloff shared by all of a texel's photons; with the prior the falloff acts
   where the paper wants it: near occlusion boundaries all photons are grazing (s̄ ≈ 0), so the
   possibly misaligned photo colour there yields to T_prev (coverage → 0). The photo wins where
   max(0, -n·r)^p > ε₀ (p = 4, ε₀ = 0.001: angles below about 80°). ``prior_weight=0`` is
   the plain normalised average; ``p = 0`` gives coverage 1/(1+ε₀) everywhere it gathers. Texels that see no photon (not visible, none within the radius)
   keep T_prev exactly and have coverage 0.

One surrogate texture per view; textures of different views are never blended (§4.3).

Conventions: :mod:`mitsuface.types` (UV origin bottom-left, texture rows top first, texel
(r, c) ↔ (u, v) = ((c + .5)/W, 1 - (r + .5)/H)) and :mod:`mitsuface.camera` (OpenCV).
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mitsuface.camera import Camera
from mitsuface.scene import RecentCache
from mitsuface.types import Mesh

#: Texels whose centre lies within this distance (texels) of a UV triangle are rasterized too
#: (clamped onto the triangle), so bilinear lookups at UV island borders see photo colours.
GUTTER_TEXELS = 1.0
#: A texel point counts as visible if the camera ray through it hits within this distance.
VISIBILITY_TOL_M = 1e-3
#: Default prior weight ε₀ of the previous texture per unit kernel weight (module docstring).
PRIOR_WEIGHT = 0.001
#: Default gather radius in pixel footprints σ_t.
MAX_DIST_PX = 3.0
#: surrogate_view(): the flow is computed with the long side at most this (pixels), then upsampled.
FLOW_MAX_SIDE = 512


@dataclass(frozen=True)
class SurrogateTexture:
    """The photo of one view projected into the texture of the geometry (§4.2).

    texture:  (T, T, 3) float32 linear RGB, top row first (OBJ UV convention).
    coverage: (T, T) float32 in [0, 1], share of each texel's colour that came from the photo
              (0 = kept the previous texture).
    view:     name of the capture view (e.g. "front").
    """

    texture: np.ndarray
    coverage: np.ndarray
    view: str


# ------------------------------------------------------------------------------ UV raster
def uv_rasterize(mesh: Mesh, size: int, gutter: float = GUTTER_TEXELS):
    """Face and barycentrics at each texel centre of a ``size × size`` texture.

    mesh:   :class:`Mesh` with per-corner UVs (OBJ convention).
    gutter: texel centres outside every UV triangle but within ``gutter`` texels of one are
            assigned to the nearest such triangle (barycentrics clamped onto it).
    Returns ``(face (size, size) int32, -1 = no face; bary (size, size, 3) float32)``. Where
    triangles overlap, the one containing the centre most deeply wins.
    """
    size = int(size)
    if size < 1:
        raise ValueError(f"uv_rasterize(): size must be positive, got {size}")
    from mitsuface.uv_raster import texel_candidates, uv_triangles
    x, y, cross = uv_triangles(mesh, size)
    # Heights of the triangle over each edge (edge i is opposite corner i), texels.
    elen = np.stack([np.hypot(x[:, 2] - x[:, 1], y[:, 2] - y[:, 1]),
                     np.hypot(x[:, 0] - x[:, 2], y[:, 0] - y[:, 2]),
                     np.hypot(x[:, 1] - x[:, 0], y[:, 1] - y[:, 0])], axis=1)
    height = np.abs(cross)[:, None] / np.maximum(elen, 1e-12)
    g = float(gutter)
    best = np.full(size * size, -np.inf)
    face = np.full(size * size, -1, np.int32)
    bary = np.zeros((size * size, 3), np.float32)
    for fpair, rows, cols, w in texel_candidates(x, y, cross, size, gutter=g, budget=1 << 21):
        score = (w * height[fpair]).min(1)          # signed distance to the triangle, texels
        ok = score >= -g
        lin = (rows * size + cols)[ok]
        score, w, fid = score[ok], w[ok], fpair[ok]
        order = np.lexsort((-score, lin))           # per texel, deepest first
        lin, score, w, fid = lin[order], score[order], w[order], fid[order]
        first = np.ones(len(lin), bool)
        first[1:] = lin[1:] != lin[:-1]
        lin, score, w, fid = lin[first], score[first], w[first], fid[first]
        better = score > best[lin]
        lin, w = lin[better], np.clip(w[better], 0.0, None)
        best[lin] = score[better]
        face[lin] = fid[better]
        bary[lin] = (w / w.sum(1, keepdims=True)).astype(np.float32)
    return face.reshape(size, size), bary.reshape(size, size, 3)


#: uv_raster_cached(): (uv hash, face_uv hash, size, gutter) → (face, bary), read-only arrays.
_UV_RASTER_CACHE = RecentCache(2)


def uv_raster_cached(mesh: Mesh, size: int, gutter: float = GUTTER_TEXELS):
    """:func:`uv_rasterize` memoised on the UV layout (``mesh.uv``, ``mesh.face_uv``), ``size``
    and ``gutter``: the texel → (face, barycentrics) map depends on nothing else, so every view
    and every refinement step of one head reuses it (2048²: about 4 s on 2 cores, 64 MB). The
    returned arrays are read-only; the 2 most recent layouts are kept.
    """
    import hashlib
    key = (hashlib.sha1(np.ascontiguousarray(mesh.uv).tobytes()).hexdigest(),
           hashlib.sha1(np.ascontiguousarray(mesh.face_uv).tobytes()).hexdigest(),
           int(size), float(gutter))

    def build():
        hit = uv_rasterize(mesh, size, gutter)
        for a in hit:
            a.setflags(write=False)
        return hit
    return _UV_RASTER_CACHE.get(key, build)


def _vertex_normals(mesh: Mesh) -> np.ndarray:
    from mitsuface.scene import vertex_normals
    return vertex_normals(mesh.vertices, mesh.faces).astype(np.float64)


def _interp(values: np.ndarray, mesh: Mesh, face: np.ndarray, bary: np.ndarray) -> np.ndarray:
    """Barycentric interpolation of per-vertex ``values`` (V, k) at (N,) faces, (N, 3) bary."""
    return np.einsum("nk,nkj->nj", bary.astype(np.float64), values[mesh.faces[face]])


def _unit(a: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(a, axis=1, keepdims=True)
    return a / np.where(n > 0, n, 1.0)


# ------------------------------------------------------------------------------ photons
def emit_photons(image: np.ndarray, mesh: Mesh, camera: Camera, p: float = 4.0,
                 hit: dict | None = None) -> dict:
    """One photon per pixel of ``image`` whose ray hits ``mesh``.

    image: (H, W, 3) float32 linear RGB (camera.height × camera.width).
    hit:   :func:`mitsuface.render.raycast` of (mesh, camera) if the caller already has it.
    Returns {``position`` (N, 3) float64 world metres, ``colour`` (N, 3) float64 linear,
    ``weight`` (N,) float64 = max(0, -n·r)^p, ``cos`` (N,) -n·r, ``pixel`` (N,) flat index}.
    """
    from mitsuface.render import raycast
    hit = raycast(mesh, camera) if hit is None else hit
    m = hit["mask"].reshape(-1)
    idx = np.nonzero(m)[0]
    fid = hit["face_id"].reshape(-1)[idx]
    bary = hit["bary"].reshape(-1, 3)[idx]
    pos = _interp(mesh.vertices.astype(np.float64), mesh, fid, bary)
    n = _unit(_interp(_vertex_normals(mesh), mesh, fid, bary))
    _, d = camera.pixel_rays()
    cos = -np.einsum("ij,ij->i", n, d[idx])
    weight = np.ones_like(cos) if p == 0 else np.maximum(cos, 0.0) ** p
    return {"position": pos, "colour": image.reshape(-1, 3)[idx].astype(np.float64),
            "weight": weight, "cos": cos, "pixel": idx}


def visible_texels(mesh: Mesh, camera: Camera, face: np.ndarray, bary: np.ndarray,
                   tol: float = VISIBILITY_TOL_M) -> dict:
    """Which rasterized texels the camera sees (ray-cast check through their projection).

    face, bary: flat (N,) int32 / (N, 3) texel faces and barycentrics (from :func:`uv_rasterize`).
    Returns {``index`` (M,) into the N texels that are visible, ``position`` (M, 3) metres,
    ``depth`` (M,) camera z, metres}.
    """
    from mitsuface.render import raycast_pixels
    V = mesh.vertices.astype(np.float64)
    X = _interp(V, mesh, face, bary)
    tri = V[mesh.faces[face]]
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    front = np.einsum("ij,ij->i", fn, camera.center - X) > 0
    uv = camera.project(X)
    inside = front & np.isfinite(uv).all(1)
    inside &= (uv[:, 0] >= -0.5) & (uv[:, 0] <= camera.width - 0.5)
    inside &= (uv[:, 1] >= -0.5) & (uv[:, 1] <= camera.height - 0.5)
    cand = np.nonzero(inside)[0]
    vis = np.zeros(len(cand), bool)
    if len(cand):
        r = raycast_pixels(mesh, camera, uv[cand])
        close = np.linalg.norm(np.nan_to_num(r["position"], nan=1e9) - X[cand], axis=1) < tol
        vis = r["mask"] & ((r["face_id"] == face[cand]) | close)
    sel = cand[vis]
    return {"index": sel, "position": X[sel], "depth": camera.to_camera(X[sel])[:, 2]}


def gather(photons: dict, texel_pos: np.ndarray, sigma: np.ndarray, k: int = 8,
           max_dist: np.ndarray | float = np.inf):
    """Σ_j w_tj c_j, Σ_j w_tj and K_t = Σ_j kernel over the k nearest photons of each texel (3-D).

    texel_pos: (M, 3) metres; sigma: (M,) Gaussian σ_t in metres; max_dist: (M,) or scalar,
    metres (photons farther away are ignored). Returns (num (M, 3), den (M,), kern (M,)) float64.
    """
    from scipy.spatial import cKDTree
    M = len(texel_pos)
    num, den = np.zeros((M, 3)), np.zeros(M)
    if M == 0 or len(photons["position"]) == 0:
        return num, den, den.copy()
    k = int(min(k, len(photons["position"])))
    tree = cKDTree(photons["position"])
    bound = float(np.max(max_dist)) if np.ndim(max_dist) else float(max_dist)
    dist, j = tree.query(texel_pos, k=k, distance_upper_bound=bound, workers=-1)
    dist, j = dist.reshape(M, k), j.reshape(M, k)
    ok = np.isfinite(dist) & (dist <= np.broadcast_to(np.asarray(max_dist, np.float64), (M,))[:, None])
    jj = np.where(ok, j, 0)
    kern = np.where(ok, np.exp(-0.5 * (np.where(ok, dist, 0.0) / sigma[:, None]) ** 2), 0.0)
    w = kern * photons["weight"][jj]
    num = np.einsum("mk,mkc->mc", w, photons["colour"][jj])
    return num, w.sum(1), kern.sum(1)


def project_photons(image: np.ndarray, mesh: Mesh, camera: Camera, texture_size: int,
                    prev_texture: np.ndarray | None = None, p: float = 4.0, k: int = 8,
                    prior_weight: float = PRIOR_WEIGHT, max_dist_px: float = MAX_DIST_PX,
                    hit: dict | None = None):
    """Project ``image`` seen by ``camera`` into the texture of ``mesh`` (§4.2, photon mapping).

    image:        (H, W, 3) float32 linear RGB, H × W = camera.height × camera.width (I^W).
    mesh:         :class:`Mesh` with UVs, world space, metres (the camera's frame of reference).
    camera:       :class:`Camera` (OpenCV convention).
    texture_size: T, the texture is T × T.
    prev_texture: (T, T, 3) float32 linear RGB kept where the photo says nothing (default zeros).
    p:            exponent of the specular falloff max(0, -n·r)^p; 0 = no falloff.
    k:            number of nearest photons gathered per texel.
    prior_weight: ε₀, weight of ``prev_texture`` per unit kernel weight (module docstring).
    max_dist_px:  gather radius in pixel footprints (σ_t = z_t / f).
    hit:          :func:`mitsuface.render.raycast` of (mesh, camera), if already computed.
    Returns ``(texture (T, T, 3) float32, coverage (T, T) float32 in [0, 1])``.
    """
    img = np.asarray(image)
    if img.ndim != 3 or img.shape[2] != 3:
        raise ValueError(f"project_photons(): expected an (H, W, 3) linear RGB image, got {img.shape}")
    if img.shape[:2] != (camera.height, camera.width):
        raise ValueError(f"project_photons(): image is {img.shape[1]}x{img.shape[0]} but the camera "
                         f"is {camera.width}x{camera.height}")
    T = int(texture_size)
    if T < 1:
        raise ValueError(f"project_photons(): texture_size must be positive, got {texture_size}")
    if prev_texture is None:
        prev = np.zeros((T, T, 3), np.float32)
    else:
        prev = np.asarray(prev_texture, np.float32)
        if prev.shape != (T, T, 3):
            raise ValueError(f"project_photons(): expected ({T}, {T}, 3) prev_texture, got {prev.shape}")
    if p < 0 or k < 1 or prior_weight < 0 or max_dist_px <= 0:
        raise ValueError(f"project_photons(): need p >= 0, k >= 1, prior_weight >= 0, max_dist_px > 0; "
                         f"got p={p}, k={k}, prior_weight={prior_weight}, max_dist_px={max_dist_px}")
    photons = emit_photons(img, mesh, camera, p, hit)
    face, bary = uv_raster_cached(mesh, T)
    face, bary = face.reshape(-1), bary.reshape(-1, 3)
    texel = np.nonzero(face >= 0)[0]
    vis = visible_texels(mesh, camera, face[texel], bary[texel])
    sigma = vis["depth"] / camera.fx
    num, den, kern = gather(photons, vis["position"], sigma, k, max_dist_px * sigma)
    tex = prev.reshape(-1, 3).astype(np.float64).copy()
    cov = np.zeros(T * T)
    t = texel[vis["index"]]
    got = den > 1e-12 * np.maximum(kern, 1e-300)
    t, num, den, eps = t[got], num[got], den[got], prior_weight * kern[got]
    tex[t] = (num + eps[:, None] * tex[t]) / (den + eps)[:, None]
    cov[t] = den / (den + eps)
    return tex.reshape(T, T, 3).astype(np.float32), cov.reshape(T, T).astype(np.float32)


# ------------------------------------------------------------------------------ run files
def save_surrogate(run_dir, view: str, tex: SurrogateTexture) -> dict:
    """Write ``RUN/surrogate/<view>.exr`` (linear), ``<view>.png`` (sRGB) and
    ``<view>_coverage.png`` (8-bit grey, 255 = all photo), each atomically. Returns the paths."""
    import cv2
    from mitsuface.imageio import _atomic_write, save_exr, save_png
    if not isinstance(tex, SurrogateTexture):
        raise TypeError(f"save_surrogate(): expected a SurrogateTexture, got {type(tex).__name__}")
    if not view or "/" in view or view.startswith("."):
        raise ValueError(f"save_surrogate(): bad view name {view!r}")
    cov = np.asarray(tex.coverage, np.float32)
    if cov.shape != tex.texture.shape[:2]:
        raise ValueError(f"save_surrogate(): coverage {cov.shape} must match texture {tex.texture.shape[:2]}")
    out = Path(run_dir) / "surrogate"
    paths = {"exr": out / f"{view}.exr", "png": out / f"{view}.png",
             "coverage": out / f"{view}_coverage.png"}
    save_exr(paths["exr"], tex.texture)
    save_png(paths["png"], tex.texture)
    ok, buf = cv2.imencode(".png", np.round(np.clip(cov, 0, 1) * 255).astype(np.uint8))
    if not ok:
        raise OSError(f"save_surrogate(): could not encode {paths['coverage']}")
    _atomic_write(paths["coverage"], buf.tobytes())
    return paths


def _photo_path(capture: Path, run: Path, view: str) -> Path:
    """The photo of ``view``: the image named in ``RUN/poses/<view>.info.json``, else searched in
    ``RUN/capture/`` (the downscaled copy ``align --max-size`` aligned, when the run folder was
    moved or renamed since), then in the capture."""
    info = run / "poses" / f"{view}.info.json"
    if info.is_file():
        img = Path(json.loads(info.read_text()).get("image", ""))
        if img.is_file():
            return img
    for folder in (run / "capture", capture / "capture", capture):
        for ext in (".jpg", ".jpeg", ".png"):
            if (folder / f"{view}{ext}").is_file():
                return folder / f"{view}{ext}"
    from mitsuface.errors import InputError
    raise InputError(f"surrogate: no photo for view '{view}' in '{capture}'")


def fitted_head(run: Path, t, metric: bool = True) -> Mesh:
    """The head ``mitsuface align`` fitted (template + ``RUN/identity.json`` weights, if any),
    times its metric ``"scale"`` (:mod:`mitsuface.metric_scale`) when the run has one and
    ``metric`` (False: the landmark-fitted head before the scale)."""
    ident = Path(run) / "identity.json"
    if not ident.is_file():
        return t.mesh
    d = json.loads(ident.read_text())
    wid = np.asarray(d["identity"], np.float32)
    s = float(d.get("scale") or 1.0) if metric else 1.0
    return t.mesh.with_vertices((s * t.shape(identity=wid)).astype(np.float32))



def render_segmentation(t, mesh: Mesh, camera: Camera, hit: dict | None = None) -> np.ndarray:
    """Seg(I^S): ray-cast face id → template region → :func:`~mitsuface.segment_face.truth_to_seg`.

    hit: :func:`mitsuface.render.raycast` of (mesh, camera), if already computed.
    Returns (H, W) uint8 labels (:data:`~mitsuface.segment_face.SEG_CLASSES`) on the camera grid.
    """
    from mitsuface.render import raycast
    from mitsuface.segment_face import truth_to_seg
    fid = (raycast(mesh, camera) if hit is None else hit)["face_id"]
    reg = np.full(fid.shape, 255, np.uint8)
    reg[fid >= 0] = t.region[fid[fid >= 0]]
    return truth_to_seg(reg, t.region_names)


def segment_render(t, mesh: Mesh, camera: Camera, lighting="ambient", spp: int = 16):
    """Seg(I^S) by the photo's own segmenter: :func:`~mitsuface.segment_face.segment_face` of an
    RGB render of ``mesh`` with the template albedo, prior = :func:`render_segmentation`.

    §4.2 segments photo and render with the same function so that the two are commensurate:
    the ray-cast labels show template regions exactly as the template has them, which a photo
    segmentation may draw differently (benchmarks/warp_flow.py compares both as Seg(I^S)).
    lighting: "ambient" or a :class:`~mitsuface.types.LightingSH` (the run's estimate).
    Returns ``((H, W) uint8 labels, source)`` with source "segment_face" or, when no face is
    found on the render (landmarker fails, e.g. profiles), "raycast" (the prior itself).
    """
    from mitsuface.detect_landmarks import detect_landmarks
    from mitsuface.imageio import linear_to_srgb8
    from mitsuface.render import render
    from mitsuface.segment_face import segment_face
    prior = render_segmentation(t, mesh, camera)
    img8 = linear_to_srgb8(render(mesh, t.albedo, camera, lighting, spp=spp))
    lm = detect_landmarks(img8)
    if lm is None or not (prior > 0).any():
        return prior, "raycast"
    return segment_face(img8, lm, prior=prior), "segment_face"


def class_iou(seg: np.ndarray, ref: np.ndarray) -> dict:
    """{class name: IoU of seg vs ref} over the non-background classes present in either map."""
    from mitsuface.segment_face import SEG_CLASSES
    out = {}
    for c, name in enumerate(SEG_CLASSES):
        a, b = seg == c, ref == c
        if c > 0 and (a | b).any():
            out[name] = round(float((a & b).sum() / (a | b).sum()), 4)
    return out


def scored_classes(seg_photo: np.ndarray, seg_render: np.ndarray) -> list:
    """Names of the classes the flow's mean IoU is taken over (§4.2 acceptance, one rule for all).

    Every non-background class present in Seg(I^R) or Seg(I^S) (its union is not empty); a class
    one map lacks scores 0. (A closed mouth's lip line is not an ``inner_mouth`` region in either
    map: :func:`~mitsuface.segment_face.merge_thin_mouth` is part of the class definition.)
    """
    from mitsuface.segment_face import SEG_CLASSES
    return [name for c, name in enumerate(SEG_CLASSES)
            if c > 0 and ((seg_render == c).any() or (seg_photo == c).any())]


def mean_class_iou(seg: np.ndarray, ref: np.ndarray, classes) -> float | None:
    """Mean of :func:`class_iou` (seg vs ref) over ``classes`` (names); None if there are none."""
    ious = class_iou(seg, ref)
    vals = [ious.get(n, 0.0) for n in classes]
    return round(float(np.mean(vals)), 4) if vals else None


def surrogate_view(photo8: np.ndarray, seg_photo, t, mesh: Mesh, camera: Camera, view: str,
                   texture_size: int = 1024, p: float = 4.0, k: int = 8, warp: bool = True,
                   laplace: bool = True, flow_side: int = FLOW_MAX_SIDE):
    """§4.2 for one view: flow f from Seg(I^R) to Seg(I^S), I^W = η(I^R, f), photon projection.

    photo8:    (H, W, 3) uint8 sRGB photo I^R (camera.height × camera.width).
    seg_photo: (H, W) uint8 Seg(I^R) or None (then :func:`~mitsuface.segment_face.segment_face`
               with the render's ray-cast labels as prior; the pipeline passes the align
               stage's ``RUN/segmentation/<view>_photo.png``).
    flow_side: f is computed on label maps whose long side is at most this (pixels) and
               bilinearly upsampled (:func:`~mitsuface.warp_flow.compute_flow_at`).
    Seg(I^S) is the ray-cast labels (:func:`render_segmentation`). :func:`segment_render` (the
    same segment_face as the photo) helps only when the photo is segmented without the ray-cast
    prior, not with it (the align stage's ``RUN/segmentation``): benchmarks/warp_flow.py.
    Returns ``(SurrogateTexture, warped (H, W, 3) float32 linear I^W, info dict)`` (wall times
    ``<stage>_s`` and process CPU times ``<stage>_cpu_s`` in seconds; per-class IoU of Seg(I^R) vs Seg(I^S) before and after warping, and their mean over
    :func:`scored_classes`).
    """
    import time
    import cv2
    from mitsuface.imageio import srgb_decode
    from mitsuface import warp_flow as wf
    from mitsuface.render import raycast
    times, cpu = {}, {}
    t0, c0 = time.perf_counter(), time.process_time()
    hit = raycast(mesh, camera)          # shared by Seg(I^S) and the photons
    seg_render, render_source = render_segmentation(t, mesh, camera, hit), "raycast"
    if seg_photo is None:
        from mitsuface.detect_landmarks import detect_landmarks
        from mitsuface.segment_face import segment_face
        seg_photo = segment_face(photo8, detect_landmarks(photo8), prior=seg_render)
    times["segmentation_s"] = time.perf_counter() - t0
    cpu["segmentation_cpu_s"] = time.process_time() - c0
    t0, c0 = time.perf_counter(), time.process_time()
    if warp:
        f = wf.compute_flow_at(seg_photo, seg_render, flow_side, wf.FlowParams(no_laplace=not laplace))
    else:
        f = np.zeros(seg_render.shape + (2,), np.float32)
    times["flow_s"] = time.perf_counter() - t0
    cpu["flow_cpu_s"] = time.process_time() - c0
    t0, c0 = time.perf_counter(), time.process_time()
    photo = srgb_decode(photo8.astype(np.float32) / 255.0).astype(np.float32)
    warped = wf.warp_image(photo, f)
    times["warp_s"] = time.perf_counter() - t0
    cpu["warp_cpu_s"] = time.process_time() - c0
    prev = cv2.resize(t.albedo.astype(np.float32), (texture_size, texture_size),
                      interpolation=cv2.INTER_AREA)
    t0, c0 = time.perf_counter(), time.process_time()
    tex, cov = project_photons(warped, mesh, camera, texture_size, prev, p=p, k=k, hit=hit)
    times["projection_s"] = time.perf_counter() - t0
    cpu["projection_cpu_s"] = time.process_time() - c0
    times["total_s"] = sum(times.values())
    times.update(cpu)
    warped_seg = wf.warp_labels(seg_photo, f)
    before, after = class_iou(seg_photo, seg_render), class_iou(warped_seg, seg_render)
    scored = scored_classes(seg_photo, seg_render)
    info = {"view": view, "p": p, "k": k, "texture_size": texture_size,
            "render_segmentation": render_source,
            "flow": "none (f = 0)" if not warp else ("segmentation flow" + ("" if laplace else ", no Laplace")),
            "flow_px": flow_side,
            "iou_before": before, "iou_after": after, "scored_classes": scored,
            "mean_iou_before": mean_class_iou(seg_photo, seg_render, scored),
            "mean_iou_after": mean_class_iou(warped_seg, seg_render, scored),
            "mean_iou_after_all_classes": round(float(np.mean(list(after.values()))), 4) if after else None,
            "max_flow_px": round(float(np.linalg.norm(f, axis=2).max()), 3),
            "covered_texels": int((cov > 0.5).sum()),
            **{k_: round(v, 3) for k_, v in times.items()}}
    return SurrogateTexture(tex, cov, view), warped, info


def surrogate_capture(capture, run, views=None, texture_size: int = 1024, p: float = 4.0,
                      k: int = 8, warp: bool = True, laplace: bool = True, template="makehuman",
                      progress: bool = True) -> dict:
    """Project every aligned view of ``capture`` into its own surrogate texture (§4.2–4.3).

    capture: synthetic subject folder, its ``capture/`` or a folder of ``<view>.jpg`` photos;
    run: a run folder written by ``mitsuface align`` (``RUN/poses/<view>.json``: camera in the
    head frame; ``RUN/identity.json``: the fitted head; ``RUN/segmentation/<view>_photo.png``:
    Seg(I^R), recomputed when missing). The previous texture is the template's default albedo.
    Writes ``RUN/surrogate/<view>.{exr,png,json}``, ``<view>_coverage.png`` and
    ``<view>_warped.png`` (I^W). Views whose ``<view>.json`` exists are skipped (resumable); a
    failing view is reported by name and the others go on. Returns {view: info or {"error"}}.
    """
    import cv2
    from tqdm import tqdm
    from mitsuface.detect_landmarks import load_rgb8
    from mitsuface.errors import InputError
    from mitsuface.imageio import _atomic_write, save_png
    from mitsuface.template import load_template
    capture, run = Path(capture), Path(run)
    poses = run / "poses"
    if not poses.is_dir():
        raise InputError(f"surrogate: '{poses}' missing; run 'mitsuface align' first")
    names = views or sorted(q.stem for q in poses.glob("*.json") if not q.name.endswith(".info.json"))
    if not names:
        raise InputError(f"surrogate: no aligned view in '{poses}'")
    t = load_template(template) if isinstance(template, str) else template
    mesh = fitted_head(run, t)
    (run / "surrogate").mkdir(exist_ok=True)
    out = {}
    for view in tqdm(names, desc="surrogate", unit="view", disable=not progress):
        meta = run / "surrogate" / f"{view}.json"
        if meta.is_file():
            out[view] = json.loads(meta.read_text())
            continue
        try:
            cam = Camera.from_json((poses / f"{view}.json").read_text())
            photo8 = load_rgb8(_photo_path(capture, run, view))
            if photo8.shape[:2] != (cam.height, cam.width):
                photo8 = cv2.resize(photo8, (cam.width, cam.height), interpolation=cv2.INTER_AREA)
            segf = run / "segmentation" / f"{view}_photo.png"
            seg = cv2.imread(str(segf), cv2.IMREAD_UNCHANGED) if segf.is_file() else None
            if seg is not None and seg.shape != (cam.height, cam.width):
                seg = None
            tex, warped, info = surrogate_view(photo8, seg, t, mesh, cam, view, texture_size, p, k,
                                               warp, laplace)
            save_surrogate(run, view, tex)
            save_png(run / "surrogate" / f"{view}_warped.png", warped)
            _atomic_write(meta, json.dumps(info, indent=1).encode())
            out[view] = info
        except Exception as exc:  # one bad view must not stop the others
            msg = f"surrogate: view '{view}': {exc}"
            print(f"mitsuface: {msg}", file=__import__("sys").stderr)
            out[view] = {"view": view, "error": str(exc)}
    if all("error" in v for v in out.values()):
        raise InputError("; ".join(f"{v}: {r['error']}" for v, r in out.items()))
    return out
