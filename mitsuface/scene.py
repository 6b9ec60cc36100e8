"""The one place where Mitsuba scenes are built: ``scenes/*.xml`` loaded with ``$param`` values.

Scenes (``SCENES``): ``head_sh`` (envmap from SH), ``head_envmap`` (HDR EXR), ``head_ambient``
(constant emitter), ``geometry`` (mesh only, for ray casting), ``refine_geometry`` (the head emits
its surrogate texture, no lighting; :func:`build_refine_scene`). The head mesh is written as a
binary PLY with per-vertex UVs (split at UV seams by :meth:`Mesh.split_for_render`, v flipped to
Mitsuba's top-left texture origin: ``v' = 1 - v``) and smooth normals of the welded mesh; the
albedo as a linear EXR. Parameter keys of a loaded head scene: ``head.vertex_positions``,
``albedo.data``, ``envmap.data`` (H, W + 2, 3) or ``ambient.radiance.value``.
"""
from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np

from mitsuface.backend import mitsuba
from mitsuface.camera import Camera
from mitsuface.envmap import check_envmap
from mitsuface.errors import InputError
from mitsuface.imageio import load_image, save_exr
from mitsuface.sh import clamp_radiance, sh_to_envmap
from mitsuface.types import LightingSH, Mesh

SCENE_DIR = Path(__file__).resolve().parent.parent / "scenes"
SCENES = ("head_sh", "head_envmap", "head_ambient", "geometry", "refine_geometry")
#: lat-long resolution (rows) of the envmap written for SH lighting (SH is smooth; 32 suffices).
SH_ENVMAP_HEIGHT = 32


def load_scene(name: str, **params):
    """``mi.load_file(scenes/<name>.xml, **params)``; values are converted to XML strings."""
    if name not in SCENES:
        raise ValueError(f"load_scene(): unknown scene {name!r}; known: {', '.join(SCENES)}")
    mi = mitsuba()
    return mi.load_file(str(SCENE_DIR / f"{name}.xml"), **{k: _xml(v) for k, v in params.items()})


def _xml(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, np.ndarray):
        return " ".join(repr(float(x)) for x in v.ravel())
    if isinstance(v, float):
        return repr(v)
    return str(v)


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted vertex normals (V, 3) float32 of a welded mesh (unit; zero where degenerate)."""
    v = vertices.astype(np.float64)
    fn = np.cross(v[faces[:, 1]] - v[faces[:, 0]], v[faces[:, 2]] - v[faces[:, 0]])
    n = np.zeros_like(v)
    for k in range(3):
        np.add.at(n, faces[:, k], fn)
    ln = np.linalg.norm(n, axis=1, keepdims=True)
    return (n / np.where(ln > 0, ln, 1)).astype(np.float32)


def write_mesh_ply(mesh: Mesh, path) -> Path:
    """Write ``mesh`` as a binary PLY for Mitsuba: split at UV seams, uv' = (u, 1 - v), normals.

    Render vertex ``i`` is welded vertex ``index[i]`` and triangle ``j`` is ``mesh.faces[j]``
    (face order is preserved, so Mitsuba's ``prim_index`` is our face index).
    """
    index, faces, uv = mesh.split_for_render()
    pos = mesh.vertices[index].astype(np.float32)
    nrm = vertex_normals(mesh.vertices, mesh.faces)[index]
    uvm = np.stack([uv[:, 0], 1.0 - uv[:, 1]], axis=1).astype(np.float32)
    vert = np.empty(len(pos), dtype=[(c, "<f4") for c in ("x", "y", "z", "nx", "ny", "nz", "u", "v")])
    for c, col in zip(("x", "y", "z", "nx", "ny", "nz", "u", "v"), np.concatenate([pos, nrm, uvm], 1).T):
        vert[c] = col
    face = np.empty(len(faces), dtype=[("n", "u1"), ("i", "<i4", (3,))])
    face["n"], face["i"] = 3, faces
    header = ("ply\nformat binary_little_endian 1.0\n"
              f"element vertex {len(pos)}\n"
              + "".join(f"property float {c}\n" for c in ("x", "y", "z", "nx", "ny", "nz", "u", "v"))
              + f"element face {len(faces)}\nproperty list uchar int vertex_indices\nend_header\n")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as f:
        f.write(header.encode("ascii"))
        f.write(vert.tobytes())
        f.write(face.tobytes())
    return path


def sensor_params(camera: Camera) -> dict:
    """XML parameters of the perspective sensor and film for an OpenCV :class:`Camera`."""
    ppo_x, ppo_y = camera.mitsuba_principal_point_offset()
    return {"width": camera.width, "height": camera.height, "fov": camera.mitsuba_fov_x(),
            "ppo_x": ppo_x, "ppo_y": ppo_y, "to_world": camera.mitsuba_to_world()}


def make_integrator(name: str = "path", max_depth: int = 3):
    """Integrator by name: ``path``/``prb``/``direct``/``prb_projective``/``direct_projective``.

    Projective ones get ``sppi=0`` (no interior-edge sampling: fast, and the silhouette term
    suffices for our closed meshes); see docs/gradients.md for which give correct gradients.
    """
    mi = mitsuba()
    d = {"type": name}
    if name in ("path", "prb", "prb_projective"):
        d["max_depth"] = max_depth
    if name.endswith("_projective"):
        d["sppi"] = 0
    if name not in ("path", "prb", "direct", "prb_projective", "direct_projective", "prb_basic"):
        raise ValueError(f"make_integrator(): unsupported integrator {name!r}")
    return mi.load_dict(d)


def _check_albedo(albedo) -> np.ndarray:
    a = np.asarray(albedo)
    if a.ndim != 3 or a.shape[2] != 3 or min(a.shape[:2]) < 1:
        raise ValueError(f"expected (H, W, 3) linear RGB albedo, got {a.shape}")
    return a.astype(np.float32)


def build_head_scene(mesh: Mesh, albedo: np.ndarray, camera: Camera, lighting="ambient", *,
                     spp: int = 64, max_depth: int = 3, workdir=None):
    """Load the head scene matching ``lighting``.

    mesh:     :class:`Mesh` (world, metres).
    albedo:   (H, W, 3) float32 linear RGB texture, top row first (OBJ UV convention).
    camera:   :class:`Camera` (fx == fy required by Mitsuba's perspective sensor).
    lighting: "ambient" (constant radiance 1), :class:`LightingSH`, a path to an HDR EXR
              lat-long map, or an (H, W, 3) radiance array in Mitsuba's lat-long orientation.
    workdir:  folder for head.ply / albedo.exr / envmap.exr (default: a temporary folder,
              deleted after loading — Mitsuba keeps the data in memory).
    """
    if not isinstance(mesh, Mesh):
        raise TypeError(f"build_head_scene(): expected a Mesh, got {type(mesh).__name__}")
    albedo = _check_albedo(albedo)
    if spp < 1:
        raise ValueError(f"build_head_scene(): spp must be >= 1, got {spp}")
    if workdir is None:
        with tempfile.TemporaryDirectory(prefix="mitsuface-scene-") as tmp:
            return build_head_scene(mesh, albedo, camera, lighting, spp=spp, max_depth=max_depth, workdir=tmp)
    work = Path(workdir)
    work.mkdir(parents=True, exist_ok=True)
    p = dict(sensor_params(camera), spp=spp, max_depth=max_depth,
             mesh_file=write_mesh_ply(mesh, work / "head.ply"),
             albedo_file=save_exr(work / "albedo.exr", albedo))
    if isinstance(lighting, str) and lighting == "ambient":
        return load_scene("head_ambient", **p)
    if isinstance(lighting, LightingSH):
        env = clamp_radiance(sh_to_envmap(lighting.coeffs, SH_ENVMAP_HEIGHT))
        return load_scene("head_sh", envmap_file=save_exr(work / "envmap.exr", env), **p)
    if isinstance(lighting, np.ndarray):
        env = check_envmap(lighting, "build_head_scene() lighting")
        return load_scene("head_envmap", envmap_file=save_exr(work / "envmap.exr", env), **p)
    if isinstance(lighting, (str, Path)):
        path = Path(lighting)
        if path.suffix.lower() != ".exr":
            raise InputError(f"build_head_scene(): lighting '{path}' must be 'ambient', LightingSH or an .exr file")
        check_envmap(load_image(path), f"build_head_scene(): lighting '{path}'")
        return load_scene("head_envmap", envmap_file=path.resolve(), **p)
    raise TypeError(f"build_head_scene(): lighting must be 'ambient', LightingSH, an EXR path or an "
                    f"(H, W, 3) array, got {type(lighting).__name__}")


def mesh_key(mesh: Mesh) -> tuple:
    """Content key of ``mesh`` (SHA-1 of vertices, faces, uv, face_uv) and the Mitsuba variant:
    the scene caches below reuse a loaded scene only for the very same geometry."""
    import hashlib
    h = hashlib.sha1()
    for a in (mesh.vertices, mesh.faces, mesh.uv, mesh.face_uv):
        a = np.ascontiguousarray(a)
        h.update(str((a.dtype.str, a.shape)).encode())
        h.update(a.tobytes())
    return h.hexdigest(), mitsuba().variant()


class RecentCache:
    """The ``size`` most recently used values of an expensive computation, by key (most recent
    last): :meth:`get` returns the cached value or builds, stores and returns it. Used for the
    loaded scenes below (loading writes the mesh as a PLY and parses the XML, about 0.1 s for a
    30k-vertex head, done tens of times per bundle round on one unchanged mesh) and for
    :func:`mitsuface.project_photons.uv_raster_cached`."""

    def __init__(self, size: int = 2):
        self.size, self.items = size, {}

    def get(self, key, build):
        hit = self.items.pop(key, None)
        if hit is None:
            hit = build()
        self.items[key] = hit
        while len(self.items) > self.size:
            self.items.pop(next(iter(self.items)))
        return hit


_GEOMETRY_SCENES = RecentCache(2)
_REFINE_RENDER_SCENES = RecentCache(2)


def build_geometry_scene(mesh: Mesh):
    """Mesh-only scene for ray casting (``scene.ray_intersect``). Read-only use: the scene is
    shared by every caller with the same mesh (:func:`mesh_key`; the 2 most recent are kept)."""
    def build():
        with tempfile.TemporaryDirectory(prefix="mitsuface-geo-") as tmp:
            return load_scene("geometry", mesh_file=write_mesh_ply(mesh, Path(tmp) / "head.ply"))
    return _GEOMETRY_SCENES.get(mesh_key(mesh), build)


def render_refine(mesh: Mesh, texture: np.ndarray, camera: Camera, spp: int = 8,
                  seed: int = 0) -> np.ndarray:
    """(h, w, 3) float32 render of :func:`build_refine_scene` (no gradients), the scene loaded
    once per mesh and image size and then only given the new texture and camera through its
    parameters (``head.emitter.radiance.data``, ``sensor.x_fov``,
    ``sensor.principal_point_offset_{x,y}``, ``sensor.to_world``): the same image as a freshly
    loaded scene (tests/test_render.py) without writing and parsing the mesh for every render."""
    mi = mitsuba()
    texture = _check_albedo(texture)
    key = (mesh_key(mesh), camera.width, camera.height)
    fresh = []

    def build():
        fresh.append(True)
        sc = build_refine_scene(mesh, texture, camera, spp=spp)
        return sc, mi.traverse(sc)
    scene, params = _REFINE_RENDER_SCENES.get(key, build)
    if not fresh:
        ppo_x, ppo_y = camera.mitsuba_principal_point_offset()
        params["head.emitter.radiance.data"] = mi.TensorXf(texture)
        params["sensor.x_fov"] = camera.mitsuba_fov_x()
        params["sensor.principal_point_offset_x"] = ppo_x
        params["sensor.principal_point_offset_y"] = ppo_y
        params["sensor.to_world"] = mi.ScalarTransform4f(camera.mitsuba_to_world().tolist())
        params.update()
    img = mi.render(scene, seed=seed, spp=spp)
    return np.asarray(img, np.float32)[..., :3]


def build_refine_scene(mesh: Mesh, texture: np.ndarray, camera: Camera, spp: int = 8, workdir=None):
    """Load ``scenes/refine_geometry.xml``: the head shows its surrogate texture T, unlit (§4.4).

    mesh:    :class:`Mesh` (world, metres), the geometry v being refined.
    texture: (H, W, 3) float32 linear RGB surrogate texture T of one view (lighting baked in),
             top row first (OBJ UV convention).
    camera:  :class:`Camera` of that view (fx == fy).
    The head is an ``area`` emitter with radiance T and a black BSDF (no other light), so a pixel
    is T(uv) and Ψ(v, T, L^a, T) needs no lighting; integrator ``prb_projective`` (``sppi=0``,
    max_depth 1). Keys: ``head.vertex_positions`` (render vertices, see
    :meth:`Mesh.split_for_render`), ``head.emitter.radiance.data``. See docs/gradients.md.
    """
    if not isinstance(mesh, Mesh):
        raise TypeError(f"build_refine_scene(): expected a Mesh, got {type(mesh).__name__}")
    texture = _check_albedo(texture)
    if spp < 1:
        raise ValueError(f"build_refine_scene(): spp must be >= 1, got {spp}")
    if workdir is None:
        with tempfile.TemporaryDirectory(prefix="mitsuface-refine-") as tmp:
            return build_refine_scene(mesh, texture, camera, spp, workdir=tmp)
    work = Path(workdir)
    work.mkdir(parents=True, exist_ok=True)
    return load_scene("refine_geometry", spp=spp, **sensor_params(camera),
                      mesh_file=write_mesh_ply(mesh, work / "head.ply"),
                      texture_file=save_exr(work / "texture.exr", texture))
