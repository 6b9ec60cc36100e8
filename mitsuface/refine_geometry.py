"""§4.4 "Optimization": refine the vertex positions v by inverse rendering with a surrogate texture.

The surrogate texture T of a view (:mod:`mitsuface.project_photons`) already contains the view's
lighting, so the differentiable render Ψ(v, T, L^a, T) needs only ambient light: the head *emits*
T (``scenes/refine_geometry.xml``, :func:`mitsuface.scene.build_refine_scene`; why an emitter and
not a BSDF: docs/gradients.md, "Surrogate-texture scene"). The objective of one view is

    E(v) = w_photo L_photo(v) + w_edge L_edge(v) + w_laplace L_laplace(v)

* L_photo = 1/|¬B| Σ_{i∉B} ‖Ψ(v)_i − I^R_i‖²        (photo I^R, background pixels B ignored;
  the paper's sum, divided by the number of foreground pixels so weights do not depend on size)
* L_edge = 1/|E| Σ_{(a,b)∈E} ((‖v_a − v_b‖ − ‖v⁰_a − v⁰_b‖) / ℓ̄⁰)²   (edge lengths vs the
  pre-optimization mesh v⁰; ℓ̄⁰ its mean edge length, so the loss is dimensionless)
* L_laplace = 1/V Σ_i ‖(Δd)_i‖² / ℓ̄⁰²,   d = v − v⁰,   (Δd)_i = d_i − 1/|N(i)| Σ_{j∈N(i)} d_j
  (uniform one-ring Laplacian of the *displacements*, not of the positions: smooth
  displacements are cheap, the features of v⁰ are kept).

L_sem (the segmentation-flow term), the multi-view schedule and camera refinement are not here yet.

Vertex arrays in Dr.Jit are flat ``mi.Float`` of length 3V (x0 y0 z0 x1 …), world space, metres,
welded vertices (:class:`mitsuface.types.Mesh`); the render mesh is split at UV seams and gets its
positions by gathering the welded ones through :meth:`Mesh.split_for_render`'s index, so seams
stay closed. Adjacency (edges, one-ring) is built once in numpy.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from mitsuface.backend import mitsuba
from mitsuface.camera import Camera
from mitsuface.types import Mesh

KEY = "head.vertex_positions"


@dataclass(frozen=True)
class OneRing:
    """Uniform one-ring Laplacian weights: (Δd)_i = d_i − Σ_k weight_k d_{col_k} over rows_k = i.

    rows, cols: (K,) int32 directed edges i → j (each undirected edge twice).
    weight:     (K,) float32, 1 / |N(rows_k)|.
    """

    rows: np.ndarray
    cols: np.ndarray
    weight: np.ndarray
    n_vertices: int


@dataclass(frozen=True)
class Weights:
    """Weights of the terms of E(v) and the Adam step (metres per iteration, roughly)."""

    photo: float = 1.0
    edge: float = 1.0
    laplace: float = 10.0
    lr: float = 2e-4


@dataclass
class RefineResult:
    """mesh: refined :class:`Mesh`; history: per-iteration losses and seconds."""

    mesh: Mesh
    history: dict = field(default_factory=dict)


# ------------------------------------------------------------------------------ adjacency
def mesh_edges(faces: np.ndarray) -> np.ndarray:
    """Unique undirected edges (E, 2) int32 (a < b) of the (F, 3) faces."""
    f = np.asarray(faces)
    if f.ndim != 2 or f.shape[1] != 3:
        raise ValueError(f"mesh_edges(): expected (F, 3) faces, got {f.shape}")
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    return np.unique(np.sort(e, axis=1), axis=0).astype(np.int32)


def one_ring(faces: np.ndarray, n_vertices: int) -> OneRing:
    """Uniform one-ring weights of the welded mesh (isolated vertices get no neighbours)."""
    e = mesh_edges(faces)
    rows = np.concatenate([e[:, 0], e[:, 1]])
    cols = np.concatenate([e[:, 1], e[:, 0]])
    deg = np.bincount(rows, minlength=n_vertices).astype(np.float64)
    return OneRing(rows.astype(np.int32), cols.astype(np.int32),
                   (1.0 / deg[rows]).astype(np.float32), int(n_vertices))


def mean_edge_length(vertices: np.ndarray, edges: np.ndarray) -> float:
    """ℓ̄⁰: mean length (metres) of ``edges`` (E, 2) on (V, 3) ``vertices``."""
    v = np.asarray(vertices, np.float64)
    return float(np.linalg.norm(v[edges[:, 0]] - v[edges[:, 1]], axis=1).mean())


# ------------------------------------------------------------------------------ losses (Dr.Jit)
def _points(v, idx):
    import drjit as dr
    mi = mitsuba()
    return dr.gather(mi.Point3f, v, mi.UInt32(np.ascontiguousarray(idx, np.uint32)))


def L_photo(render, photo: np.ndarray, mask: np.ndarray):
    """§4.4 L_photo = 1/|¬B| Σ_{i∉B} ‖Ψ_i − I^R_i‖² (a differentiable ``mi.Float`` scalar).

    render: (H, W, 3) ``mi.TensorXf`` linear RGB (Ψ, e.g. ``mi.render(scene, params)``).
    photo:  (H, W, 3) float32 linear RGB photo I^R.
    mask:   (H, W) bool, True = not background (i ∉ B).
    """
    import drjit as dr
    mi = mitsuba()
    p, m = np.asarray(photo, np.float32), np.asarray(mask, bool)
    h, w = render.shape[0], render.shape[1]
    if p.shape != (h, w, 3) or m.shape != (h, w):
        raise ValueError(f"L_photo(): expected ({h}, {w}, 3) photo and ({h}, {w}) mask, "
                         f"got {p.shape} and {m.shape}")
    n = max(int(m.sum()), 1)
    wgt = mi.TensorXf(np.repeat(m[..., None], 3, axis=2).astype(np.float32) / n)
    return dr.sum(dr.square(render[..., :3] - mi.TensorXf(p)) * wgt, axis=None).array


def L_edge(v, v0, edges: np.ndarray, scale: float):
    """§4.4 L_edge = 1/|E| Σ_e ((‖v_a − v_b‖ − ‖v⁰_a − v⁰_b‖) / ℓ̄⁰)².

    v, v0: flat ``mi.Float`` (3V,) welded positions, metres (v0 constant); edges: (E, 2) int32;
    scale: ℓ̄⁰ metres (:func:`mean_edge_length`).
    """
    import drjit as dr
    a, b = edges[:, 0], edges[:, 1]
    l = dr.norm(_points(v, a) - _points(v, b))
    l0 = dr.norm(_points(v0, a) - _points(v0, b))
    return dr.mean(dr.square((l - l0) / scale))


def L_laplace(v, v0, ring: OneRing, scale: float):
    """§4.4 L_laplace = 1/V Σ_i ‖(Δd)_i‖² / ℓ̄⁰², d = v − v⁰, uniform one-ring Δ (:class:`OneRing`).

    v, v0: flat ``mi.Float`` (3V,) welded positions, metres; scale: ℓ̄⁰ metres.
    """
    import drjit as dr
    mi = mitsuba()
    d = dr.unravel(mi.Point3f, v - v0)
    nb = dr.zeros(mi.Point3f, ring.n_vertices)
    dr.scatter_add(nb, _points(v - v0, ring.cols) * mi.Float(ring.weight),
                   mi.UInt32(ring.rows.astype(np.uint32)))
    return dr.mean(dr.squared_norm(d - nb)) / (scale * scale)


# ------------------------------------------------------------------------------ optimization
def render_index(mesh: Mesh) -> np.ndarray:
    """(3R,) uint32 indices into the flat welded positions for the flat render positions."""
    index, _, _ = mesh.split_for_render()
    return (3 * index.astype(np.int64)[:, None] + np.arange(3)).ravel().astype(np.uint32)


def refine_view(mesh: Mesh, texture: np.ndarray, camera: Camera, photo: np.ndarray,
                mask: np.ndarray, iters: int, weights: Weights = Weights(), spp: int = 8,
                seed: int = 0) -> RefineResult:
    """Single-view §4.4 optimization of the welded vertex positions with Adam.

    mesh:    initial :class:`Mesh` v⁰ (world, metres) with UVs; texture: (T, T, 3) float32
             surrogate texture of this view; camera: its :class:`Camera`; photo: (H, W, 3)
             float32 linear RGB I^R; mask: (H, W) bool foreground (i ∉ B); iters: Adam steps.
    Every iteration re-renders the same scene (``head.vertex_positions`` gathered from the
    welded v, so UV seams stay closed) with a new seed. Returns the refined mesh and a history
    of ``L_photo``, ``L_edge``, ``L_laplace``, ``E`` and ``seconds`` per iteration.
    """
    import drjit as dr
    from mitsuface.scene import build_refine_scene
    mi = mitsuba()
    if iters < 0:
        raise ValueError(f"refine_view(): iters must be >= 0, got {iters}")
    if np.asarray(photo).shape != (camera.height, camera.width, 3):
        raise ValueError(f"refine_view(): expected ({camera.height}, {camera.width}, 3) photo, "
                         f"got {np.asarray(photo).shape}")
    scene = build_refine_scene(mesh, texture, camera, spp=spp)
    params = mi.traverse(scene)
    idx = mi.UInt32(render_index(mesh))
    edges = mesh_edges(mesh.faces)
    ring = one_ring(mesh.faces, mesh.n_vertices)
    scale = mean_edge_length(mesh.vertices, edges)
    v0 = mi.Float(mesh.vertices.astype(np.float32).ravel())
    opt = mi.ad.Adam(lr=weights.lr)
    opt["v"] = mi.Float(mesh.vertices.astype(np.float32).ravel())
    hist = {k: [] for k in ("L_photo", "L_edge", "L_laplace", "E", "seconds")}
    for it in range(iters):
        t0 = time.perf_counter()
        v = opt["v"]
        params[KEY] = dr.gather(mi.Float, v, idx)
        params.update()
        img = mi.render(scene, params, seed=seed + it, spp=spp)
        terms = {"L_photo": L_photo(img, photo, mask), "L_edge": L_edge(v, v0, edges, scale),
                 "L_laplace": L_laplace(v, v0, ring, scale)}
        E = weights.photo * terms["L_photo"] + weights.edge * terms["L_edge"] + weights.laplace * terms["L_laplace"]
        dr.backward(E)
        opt.step()
        for k, x in terms.items():
            hist[k].append(float(x[0]))
        hist["E"].append(float(E[0]))
        hist["seconds"].append(time.perf_counter() - t0)
    out = np.array(opt["v"], np.float32).reshape(-1, 3)
    return RefineResult(mesh.with_vertices(out), hist)


def photo_loss(mesh: Mesh, texture: np.ndarray, camera: Camera, photo: np.ndarray,
               mask: np.ndarray, spp: int = 32, seed: int = 1000) -> float:
    """L_photo of ``mesh`` (no gradients), for before/after comparisons."""
    from mitsuface.scene import build_refine_scene
    mi = mitsuba()
    img = mi.render(build_refine_scene(mesh, texture, camera, spp=spp), seed=seed, spp=spp)
    return float(L_photo(img, photo, mask)[0])
