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

§4.3 adds the segmentation-flow term L_sem^k (:func:`sample_points`, :func:`sem_targets`,
:func:`L_sem`), §4.4 sums the per-view terms over views with one shared v (:func:`refine_views`)
inside an outer schedule (:func:`refine_schedule`: front view first, then all views, re-align /
re-flow / re-project between outer iterations). With ``Weights.camera_lr > 0`` the camera
extrinsics are refined jointly with v (§4.4, "camera extrinsics are refined jointly"): a rigid
correction per view in its camera frame (:func:`camera_correction`, :func:`corrected_camera`),
optimised by the same losses plus a weak prior toward zero.

What moves the geometry (measured, docs/gradients.md): each view renders only its own
surrogate texture, so L_photo carries the silhouette and the warp (the same segmentation flow
as L_sem) and no cross-view information; its per-vertex gradient is Monte-Carlo noise with a
smooth useful component. The working configuration is :data:`SEM_LARGESTEPS`: L_sem only, the
Large Steps parameterisation (``Weights.largesteps``), samples near segmentation boundaries
(:func:`boundary_band`), a few hundred cheap iterations per outer iteration.

L_sem sign convention
---------------------
:func:`mitsuface.warp_flow.compute_flow` ``(seg_photo, seg_render_k)`` returns f on the render
grid with ``η(1(Seg(I^R)), f)(x) = 1(Seg(I^R))(x + f(x)) ≈ 1(Seg(I^{S,k}))(x)``: what the render
shows at pixel x the photo shows at x + f(x). So the surface point seen at render pixel x_j should
move to x_j + f(x_j), and with *this* f

    L_sem^k(v) = 1/J Σ_j ‖Ψ̃(v_j) − Ψ̃(v^k_j) − f(x_j)‖²,   Ψ̃(v^k_j) = x_j (the pixel centre).

The paper writes "+ f^k_j" with f^k the flow that warps 1(Seg(I^{S,k})) *to* 1(Seg(I^R)), the
opposite direction; to first order f^k = −f, the same objective. The target pixel
x_j + f(x_j) is precomputed (:func:`sem_targets`); tests/test_refine_geometry.py checks that a
photo segmentation shifted by +d px moves the optimum's projections by +d.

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
    """Weights of the terms of E(v) and the Adam step (metres per iteration, roughly).

    sem weighs L_sem (px², so ~1e-3 puts a 3 px flow on the scale of a 0.01 L_photo);
    views_scale_regularizers multiplies edge and laplace by the number of views (§4.4: balance the
    forces of several views).
    largesteps: λ of the Large Steps parameterisation (Nicolet et al. 2021, ``mi.ad.LargeSteps``):
    0 = Adam on the vertex positions v; λ > 0 = uniform Adam on u = (I + λL) v (L the
    combinatorial Laplacian of the welded mesh), v = (I + λL)⁻¹ u, which diffuses the noisy,
    sparse per-vertex gradients over the surface. lr is then the step of u (metres for a
    smooth motion, since L·const = 0).
    sem_min_cos: L_sem keeps only sample points whose surface faces the camera with
    −n·r ≥ sem_min_cos (r the unit ray; 0 = every front-facing point): at grazing angles the flow
    is least reliable and a small screen motion asks for a large 3D one (ear folds flipped).
    camera_lr: Adam step (px per iteration, roughly) of the per-view rigid camera corrections
    q_k (:func:`camera_correction`; 0 = cameras fixed, the default); camera_prior: weight of the
    prior E_cam = camera_prior · Σ_k ‖q_k‖² (q in px, so E_cam is in px² like L_sem; 1e-5 is 1 %
    of w_sem = 1e-3: it only settles directions the losses leave free); camera_warmup: the first
    camera_warmup iterations of every :func:`refine_views` call move only the cameras (v held at
    v^k), so a camera that is many px off is corrected before the geometry bends to it.
    lr_final, lr_decay_from: the step sizes (lr, camera_lr, head_lr) stay constant for the first
    lr_decay_from of the steps of every :func:`refine_views` call, then fall by a half cosine to
    lr_final × their value at the last step (:func:`lr_multiplier`; lr_final = 1: constant).
    xview: weight of L_xview, the cross-view texture parallax terms (px², like L_sem;
    :mod:`mitsuface.cross_view`, :attr:`RefineView.xview`); 0 = off.
    head_lr: Adam step (px per iteration, roughly) of one rigid motion of the whole head g
    (:func:`head_motion`; 0 = off, the default): the data terms see v' = ΔR(ω)(v − c) + c + τ,
    the regularizers L_edge and L_laplace see v, so a rotation or shift of the whole head costs
    nothing and the ears and the back of the head go with the face instead of the face bending
    into the pose the cameras show; head_warmup: the first head_warmup iterations of every
    :func:`refine_views` call move only g (v held), so the pose is settled before the shape.
    With ``camera_fixed=None`` and camera_lr > 0, g and a common motion of all cameras are one
    gauge freedom (only the camera prior separates them). Measured in ``scenes/refine_xview.toml``
    on seeds 42–44 (``benchmarks/results/refine_dev_ears_head.json``): head_lr 0.1 moved the head
    ≤ 0.23° per outer iteration (the vertices take the pose change first), with head_warmup 60
    and head_lr 0.5 0.3–0.6°; the ears of seed 43 stayed above the landmark-fitted start and the medians moved
    within the run-to-run spread (one of three lower), so it is off in every shipped config.
    """

    photo: float = 1.0
    edge: float = 1.0
    laplace: float = 10.0
    lr: float = 2e-4
    sem: float = 1e-3
    views_scale_regularizers: bool = False
    largesteps: float = 0.0
    sem_min_cos: float = 0.0
    camera_lr: float = 0.0
    camera_prior: float = 1e-5
    camera_warmup: int = 0
    xview: float = 0.0
    head_lr: float = 0.0
    head_warmup: int = 0
    lr_final: float = 1.0
    lr_decay_from: float = 0.5


def lr_multiplier(it: int, iters: int, final: float = 1.0, start: float = 0.5) -> float:
    """The step-size factor of Adam step ``it`` (0-based) of ``iters`` (:attr:`Weights.lr_final`).

    1 for the first ``start`` fraction of the steps, then a half cosine down to ``final`` at the
    last step (``final = 1``: constant, the default). A constant step leaves Adam's last iterate
    wandering around the optimum by about one step; the decay lets it settle (tested). Measured in
    ``scenes/refine_xview.toml`` with lr_final 0.1 (development seeds 21–23, README): 2 of 3 a
    little lower, 1 higher — that objective is still falling at step 300 — so it is off.
    """
    if not (0.0 < final <= 1.0) or not (0.0 <= start < 1.0):
        raise ValueError(f"lr_multiplier(): need 0 < final <= 1 and 0 <= start < 1, got {final}, {start}")
    if final == 1.0 or iters <= 1:
        return 1.0
    t = it / (iters - 1)
    p = min(max((t - start) / (1.0 - start), 0.0), 1.0)
    return final + (1.0 - final) * 0.5 * (1.0 + np.cos(np.pi * p))


#: The best configuration measured by benchmarks/refine_multiview.py (truth cameras, template
#: start, seeds 1–3 at 256 px; benchmarks/results/refine_multiview.json ``largesteps_study``):
#: L_sem only (L_photo adds Monte-Carlo noise and no information the flow does not carry, see
#: docs/gradients.md "What moves the geometry"), Large Steps λ = 100, uniform Adam lr 3e-3,
#: :data:`SEM_ITERS` iterations per outer iteration, :data:`SEM_OUTER` outer iterations with all
#: views (flows and :func:`sem_mask` recomputed on the refined mesh before each).
SEM_LARGESTEPS = Weights(photo=0.0, sem=1e-3, edge=1.0, laplace=10.0, lr=3e-3, largesteps=100.0)
SEM_ITERS, SEM_OUTER = 300, 3
#: L_sem samples: within SEM_BAND_PX of a boundary of Seg(I^{S,k}) (:func:`boundary_band`), none
#: on the template regions SEM_EXCLUDE (ear folds flipped on seed 2 otherwise: 38–44 triangles).
SEM_BAND_PX, SEM_EXCLUDE = 2.0, ("ears",)
#: :func:`sem_mask` ``edges``: the boundaries of Seg(I^{S,k}) whose neighbourhood L_sem samples.
SEM_EDGES = ("all", "no_label", "contour")


@dataclass(frozen=True)
class RefineView:
    """One view of the multi-view objective (§4.4).

    texture: (T, T, 3) float32 linear RGB surrogate texture of this view (lighting baked in).
    camera:  its :class:`Camera`; photo: (H, W, 3) float32 linear RGB I^R;
    mask:    (H, W) bool, True = not background for L_photo.
    flow:    optional (H, W, 2) float32 px segmentation flow f on the render grid of the *start*
             mesh of this refinement (:func:`mitsuface.warp_flow.compute_flow` (seg_photo,
             seg_render)); None = no L_sem for this view.
    sem_mask: optional (H, W) bool, the pixels whose sample points L_sem uses (e.g. non-background
             of Seg(I^{S,k})); None = every pixel the start mesh covers.
    xview:   L_xview terms of this view: a tuple of (:class:`SemSamples` of the start mesh,
             (J, 3) m points X*, (J, 3) unit normals, (J,) px per metre) — :func:`L_xview`'s
             arguments, :meth:`mitsuface.cross_view.XViewPair.term`; () = none.
    """

    texture: np.ndarray
    camera: Camera
    photo: np.ndarray
    mask: np.ndarray
    flow: np.ndarray | None = None
    sem_mask: np.ndarray | None = None
    xview: tuple = ()


@dataclass(frozen=True)
class SemSamples:
    """Sample points of L_sem^k (§4.3): sub-triangle locations seen at pixel centres.

    face:  (J,) int32 index into ``mesh.faces`` (welded); bary: (J, 3) float32 corner weights;
    pixel: (J, 2) float64 (u, v) OpenCV pixel centre each point rasterizes to (= Ψ̃(v^k_j)).
    """

    face: np.ndarray
    bary: np.ndarray
    pixel: np.ndarray


@dataclass
class RefineResult:
    """mesh: refined :class:`Mesh`; history: per-iteration losses and seconds.

    cameras: the views' cameras after the refinement, one :class:`Camera` per view in the order
    given (= the input cameras unless ``Weights.camera_lr > 0``); camera_q: (K, 6) float64 the
    corrections q_k (px units, :func:`camera_correction`) that turned the input cameras into them.
    """

    mesh: Mesh
    history: dict = field(default_factory=dict)
    cameras: list = field(default_factory=list)
    camera_q: np.ndarray | None = None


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


def L_laplace(v, v0, ring: OneRing, scale: float, omega=None):
    """§4.4 L_laplace = 1/V Σ_i ω_i ‖(Δd)_i‖² / ℓ̄⁰², d = v − v⁰, uniform one-ring Δ (:class:`OneRing`).

    v, v0: flat ``mi.Float`` (3V,) welded positions, metres; scale: ℓ̄⁰ metres; omega: optional
    ``mi.Float`` (V,) per-vertex weights ω_i (None: 1 everywhere, the paper's term).
    """
    import drjit as dr
    mi = mitsuba()
    d = dr.unravel(mi.Point3f, v - v0)
    nb = dr.zeros(mi.Point3f, ring.n_vertices)
    dr.scatter_add(nb, _points(v - v0, ring.cols) * mi.Float(ring.weight),
                   mi.UInt32(ring.rows.astype(np.uint32)))
    sq = dr.squared_norm(d - nb)
    return dr.mean(sq if omega is None else omega * sq) / (scale * scale)


# ------------------------------------------------------------------------------ L_sem (§4.3)
def sample_points(mesh: Mesh, camera: Camera, mask: np.ndarray | None = None,
                  min_cos: float = -1.0) -> SemSamples:
    """§4.3 sample points v^k_j: the surface points that ray-cast to non-background pixel centres.

    mesh: :class:`Mesh` v^k (world, metres); camera: the view's :class:`Camera`;
    mask: optional (H, W) bool restricting the pixels (e.g. non-background of Seg(I^{S,k}));
    pixels the mesh does not cover are always dropped, and so are points whose face normal n has
    −n·r < ``min_cos`` (r the unit camera ray; −1 keeps all). Returns :class:`SemSamples` (J points,
    row-major pixel order), barycentric in the welded faces, so v_j follows the vertices.
    """
    from mitsuface.render import raycast
    rc = raycast(mesh, camera)
    keep = rc["mask"]
    if mask is not None:
        m = np.asarray(mask, bool)
        if m.shape != keep.shape:
            raise ValueError(f"sample_points(): expected ({camera.height}, {camera.width}) mask, "
                             f"got {m.shape}")
        keep = keep & m
    if min_cos > -1.0:
        n = face_normals(mesh, np.maximum(rc["face_id"], 0))
        keep = keep & (facing_cosine(n, np.nan_to_num(rc["position"]), camera) >= min_cos)
    rows, cols = np.nonzero(keep)
    return SemSamples(rc["face_id"][rows, cols].astype(np.int32),
                      rc["bary"][rows, cols].astype(np.float32),
                      np.stack([cols, rows], axis=1).astype(np.float64))


def face_normals(mesh: Mesh, face: np.ndarray) -> np.ndarray:
    """(..., 3) float64 unit normals of the faces ``face`` (int array, any shape) of ``mesh``."""
    v = mesh.vertices.astype(np.float64)
    f = mesh.faces[face]
    n = np.cross(v[f[..., 1]] - v[f[..., 0]], v[f[..., 2]] - v[f[..., 0]])
    return n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-30)


def facing_cosine(normals: np.ndarray, points: np.ndarray, camera: Camera) -> np.ndarray:
    """−n·r (...,) of unit normals (..., 3) at points (..., 3) m, r the unit ray from
    ``camera``'s centre: 1 = facing the camera, ≤ 0 = seen edge-on or from behind."""
    r = np.asarray(points, np.float64) - camera.center
    r /= np.maximum(np.linalg.norm(r, axis=-1, keepdims=True), 1e-30)
    return -(normals * r).sum(-1)


def _label_edges(s: np.ndarray, inner_only: bool = False) -> np.ndarray:
    """(H, W) bool: both pixels of every 4-neighbour pair of ``s`` with different labels (with
    ``inner_only``, only pairs whose labels are both > 0)."""
    h = s[:, 1:] != s[:, :-1]
    v = s[1:, :] != s[:-1, :]
    if inner_only:
        h &= (s[:, 1:] > 0) & (s[:, :-1] > 0)
        v &= (s[1:, :] > 0) & (s[:-1, :] > 0)
    e = np.zeros(s.shape, bool)
    e[:, 1:] |= h
    e[:, :-1] |= h
    e[1:, :] |= v
    e[:-1, :] |= v
    return e


def boundary_band(seg: np.ndarray, radius_px: float) -> np.ndarray:
    """(H, W) bool: pixels within ``radius_px`` of a label boundary of ``seg`` (H, W) int labels
    (e.g. Seg(I^{S,k}), 0 = background), the boundary pixels included.

    Used as :attr:`RefineView.sem_mask`: the segmentation flow f is *measured* only at region
    boundaries and Laplace-interpolated inside the regions (§4.2 post-process), so the interior
    targets of L_sem are guesses. Measured on seed 1 (256 px, template start, truth labels) against
    the true screen motion of the sample points: end-point error median 0.63–0.69 px within 2 px of
    a boundary, 0.8–3.1 px beyond 16 px (front view worst).
    """
    from scipy import ndimage
    s = np.asarray(seg)
    if s.ndim != 2:
        raise ValueError(f"boundary_band(): expected (H, W) labels, got {s.shape}")
    edge = _label_edges(s)
    if not edge.any():
        return edge
    return ndimage.distance_transform_edt(~edge) < radius_px


def sem_mask(template, mesh: Mesh, camera: Camera, seg_render: np.ndarray,
             band_px: float = SEM_BAND_PX, exclude=SEM_EXCLUDE,
             edges: str = "all") -> np.ndarray:
    """The L_sem sample pixels of :data:`SEM_LARGESTEPS` (:attr:`RefineView.sem_mask`), (H, W) bool.

    template: :class:`~mitsuface.types.Template` (its per-face ``region`` labels); mesh: the
    current v^k (template topology); camera: the view; seg_render: (H, W) int Seg(I^{S,k}) of
    that render (0 = background, e.g. :func:`mitsuface.project_photons.render_segmentation`).
    True = not background, within ``band_px`` of a segmentation boundary (0 = no band limit) and
    not on a template region named in ``exclude``. ``edges`` picks the boundaries L_sem may
    sample near (:data:`SEM_EDGES`): "all"; "no_label" drops the pixels within
    ``max(band_px, 2) + 1`` px of a *label edge of the face* — a background-class pixel the mesh
    still covers (neck, scalp: §4.2 merges them into the background), i.e. the chin/neck and
    hairline, which the photo segmentation draws from the landmark outline and GrabCut and the
    render from the template's region boundary: two definitions of one line, not an occluding
    contour (:func:`label_edge_band`); "contour" also drops those near the inner boundaries
    (nose, lips, brows, eyes: between two face classes, also drawn differently by the two
    segmentations), leaving the occluding contour against the background.
    """
    from mitsuface.synth import BACKGROUND_LABEL, label_map
    seg = np.asarray(seg_render)
    if seg.shape != (camera.height, camera.width):
        raise ValueError(f"sem_mask(): expected ({camera.height}, {camera.width}) seg_render, "
                         f"got {seg.shape}")
    m = seg > 0
    if band_px > 0:
        m &= boundary_band(seg, band_px)
    if edges not in SEM_EDGES:
        raise ValueError(f"sem_mask(): edges must be one of {', '.join(SEM_EDGES)}, got {edges!r}")
    r = max(float(band_px), 2.0) + 1.0
    if exclude or edges != "all":
        labels = label_map(template, mesh, camera)
        if exclude:
            m &= ~np.isin(labels, [template.region_id(n) for n in exclude])
        if edges != "all":
            m &= ~label_edge_band(seg, labels != BACKGROUND_LABEL, r)
        if edges == "contour":
            m &= ~inner_edge_band(seg, r)
    return m


def inner_edge_band(seg: np.ndarray, radius_px: float) -> np.ndarray:
    """(H, W) bool: pixels within ``radius_px`` of a boundary between two *face* classes of
    ``seg`` (H, W) int (both sides > 0: nose, lips, brows, eyes against skin or each other)."""
    from scipy import ndimage
    e = _label_edges(np.asarray(seg), inner_only=True)
    if not e.any():
        return e
    return ndimage.distance_transform_edt(~e) <= radius_px


def label_edge_band(seg: np.ndarray, covered: np.ndarray, radius_px: float) -> np.ndarray:
    """(H, W) bool: pixels within ``radius_px`` of a background-class pixel of ``seg`` (H, W) int
    (0 = background) that the mesh covers (``covered`` (H, W) bool): the neighbourhood of the
    face's label edges (skin against neck/scalp), as opposed to its occluding contour."""
    from scipy import ndimage
    s, c = np.asarray(seg), np.asarray(covered, bool)
    if s.shape != c.shape:
        raise ValueError(f"label_edge_band(): seg {s.shape} and covered {c.shape} differ")
    on_head_bg = (s == 0) & c
    if not on_head_bg.any():
        return np.zeros(s.shape, bool)
    return ndimage.distance_transform_edt(~on_head_bg) <= radius_px


#: :func:`contour_normal_flow`: Gaussian σ (px) of the signed distance whose gradient gives the
#: contour normal (smooths the pixel staircase of the rasterized silhouette).
CONTOUR_NORMAL_SIGMA_PX = 1.5
#: [run] sem_flow: the flow L_sem pulls its samples by — "full" f, "normal" (its component
#: along the occluding contour's normal, :func:`contour_normal_flow`), "distance" (no label
#: flow: the normal offset between the two silhouettes' signed distances,
#: :func:`contour_distance_flow`) or "gated" (f, without the samples f moves ≥
#: :data:`SEM_GATE_PX` further than the photo silhouette is from them, :func:`contour_flow_gate`).
SEM_FLOWS = ("full", "normal", "distance", "gated")
#: :func:`contour_flow_gate`: the most (px) a contour sample's flow may exceed its distance to the
#: photo silhouette.
SEM_GATE_PX = 3.0


def contour_normal_flow(flow: np.ndarray, seg_render: np.ndarray,
                        sigma_px: float = CONTOUR_NORMAL_SIGMA_PX) -> np.ndarray:
    """f projected on the image normal n of the render's occluding contour: (f·n) n, (H, W, 2)
    float32 px.

    flow: (H, W, 2) px, ``compute_flow(seg_photo, seg_render)``; seg_render: (H, W) int
    Seg(I^{S,k}) (0 = background). n is the normalised gradient of the silhouette's signed
    distance (outside positive), blurred by ``sigma_px``; it is meaningful within a few px of
    the face/background boundary, where L_sem's "contour" samples lie (:func:`sem_mask`).
    Why: a silhouette only fixes where its boundary lies across it; along the boundary the
    label flow is whatever its smoothness carries in from elsewhere (the chin and hairline label
    edges), and pulling contour samples along it slides the surface for nothing. Measured on
    the preset's runs of seeds 73–75 (outer iteration 1, front / ±45°, contour samples): median
    |normal| 0.28–0.83 px against |tangential| 0.45–3.39 px.
    """
    f = np.asarray(flow, np.float32)
    seg = np.asarray(seg_render)
    if f.ndim != 3 or f.shape[2] != 2 or f.shape[:2] != seg.shape:
        raise ValueError(f"contour_normal_flow(): flow {f.shape} and seg_render {seg.shape} "
                         f"must be (H, W, 2) and (H, W)")
    n = contour_normal(seg, sigma_px)
    return (np.sum(f * n, axis=2, keepdims=True) * n).astype(np.float32)


def contour_normal(seg_render: np.ndarray, sigma_px: float = CONTOUR_NORMAL_SIGMA_PX) -> np.ndarray:
    """(H, W, 2) float32 outward unit normal n of the silhouette of ``seg_render`` (H, W) int
    (0 = background): the normalised gradient of its signed distance (outside positive, OpenCV's
    5×5 L2 distance transform), blurred by ``sigma_px``; (0, 0) where the gradient vanishes."""
    import cv2
    fg = (np.asarray(seg_render) > 0).astype(np.uint8)
    sd = (cv2.distanceTransform(1 - fg, cv2.DIST_L2, 5)
          - cv2.distanceTransform(fg, cv2.DIST_L2, 5)).astype(np.float32)
    if sigma_px > 0:
        sd = cv2.GaussianBlur(sd, (0, 0), sigma_px)
    return _unit_gradient(sd)


def _unit_gradient(sd: np.ndarray) -> np.ndarray:
    """(H, W, 2) float32: ∇sd / ‖∇sd‖ of an (H, W) float32 field (3×3 Sobel), (0, 0) where it
    vanishes."""
    import cv2
    n = np.dstack([cv2.Sobel(sd, cv2.CV_32F, 1, 0, ksize=3), cv2.Sobel(sd, cv2.CV_32F, 0, 1, ksize=3)])
    norm = np.linalg.norm(n, axis=2, keepdims=True)
    return np.where(norm > 1e-6, n / np.maximum(norm, 1e-6), 0.0).astype(np.float32)


def _signed_distance(fg: np.ndarray, sigma_px: float) -> np.ndarray:
    """(H, W) float32 px, distance to the boundary of ``fg`` (H, W) bool, positive outside,
    Gaussian-blurred by ``sigma_px`` (0 = not blurred). Exact Euclidean distances between pixel
    centres, less half a pixel: the boundary lies between the last pixel in and the first out."""
    import cv2
    from scipy import ndimage
    m = np.asarray(fg, bool)
    if m.all() or not m.any():
        return np.full(m.shape, -1e3 if m.all() else 1e3, np.float32)
    sd = np.where(m, 0.5 - ndimage.distance_transform_edt(m),
                  ndimage.distance_transform_edt(~m) - 0.5).astype(np.float32)
    return cv2.GaussianBlur(sd, (0, 0), sigma_px) if sigma_px > 0 else sd


def contour_distance_flow(seg_photo: np.ndarray, seg_render: np.ndarray,
                          sigma_px: float = CONTOUR_NORMAL_SIGMA_PX) -> np.ndarray:
    """The silhouette offset as a flow: f(x) = (s_R(x) − s_P(x)) n_P(x), (H, W, 2) float32 px.

    seg_photo: (H, W) int Seg(I^R) of the photo, seg_render: (H, W) int Seg(I^{S,k}) of the
    render (0 = background, same grid). s_P, s_R: signed distances (px, outside positive, blurred
    by ``sigma_px``) to the face/background boundaries of the two; n_P = ∇s_P / ‖∇s_P‖. To first
    order s_P(x + f(x)) = s_R(x): a sample d px inside the render's silhouette is sent to the
    point d px inside the photo's, along the photo silhouette's normal.
    Why (the "distance" [run] sem_flow, for L_sem's occluding-contour samples, ``sem_edges =
    "contour"``): the label flow f^k at those samples is a dense flow's value at a boundary and
    carries what its smoothness brings in from the label edges nearby. Measured on the preset's
    runs of seeds 87–92 (512 px, both outer iterations, front / ±45°;
    ``benchmarks/sem_contour_flow_diag.py``): its targets land on the photo's silhouette (median
    |s_P| 0.9 px), but 0–337 samples per view (of 458–1052) move ≥ 3 px further than the photo
    silhouette is from them, and those carry 0–87 % of Σ‖f‖² (seed 88, outer iteration
    1, front: 11 samples at the jaw corner, where the render's contour meets its chin/neck label
    edge, with f·n ≈ +9.7 px against a silhouette ~2 px away).
    """
    p, r = np.asarray(seg_photo), np.asarray(seg_render)
    if p.shape != r.shape or p.ndim != 2:
        raise ValueError(f"contour_distance_flow(): seg_photo {p.shape} and seg_render {r.shape} "
                         f"must be the same (H, W)")
    sp, sr = _signed_distance(p > 0, sigma_px), _signed_distance(r > 0, sigma_px)
    return ((sr - sp)[..., None] * _unit_gradient(sp)).astype(np.float32)


def contour_flow_gate(flow: np.ndarray, seg_photo: np.ndarray, excess_px: float = SEM_GATE_PX) -> np.ndarray:
    """(H, W) bool: pixels x whose flow is at most ``excess_px`` longer than their distance to
    the photo's silhouette, ‖f(x)‖ − |s_P(x)| < ``excess_px`` (the "gated" [run] sem_flow: L_sem
    keeps only these contour samples).

    flow: (H, W, 2) px, ``compute_flow(seg_photo, seg_render)``; seg_photo: (H, W) int Seg(I^R)
    (0 = background); s_P its signed distance (px). A contour sample has to travel about
    |s_P(x)| to reach the photo's silhouette; a flow much longer than that slides it along the
    contour or carries a label edge's offset (:func:`contour_distance_flow`'s measurements).
    """
    f = np.asarray(flow, np.float32)
    p = np.asarray(seg_photo)
    if f.ndim != 3 or f.shape[2] != 2 or f.shape[:2] != p.shape:
        raise ValueError(f"contour_flow_gate(): flow {f.shape} and seg_photo {p.shape} "
                         f"must be (H, W, 2) and (H, W)")
    return np.linalg.norm(f, axis=2) - np.abs(_signed_distance(p > 0, 0.0)) < excess_px


def sem_targets(samples: SemSamples, flow: np.ndarray) -> np.ndarray:
    """Target pixels x_j + f(x_j) (J, 2) float64 of L_sem, f from ``compute_flow(seg_photo,
    seg_render_k)`` (H, W, 2) px on the render grid (sign: module docstring)."""
    f = np.asarray(flow, np.float32)
    if f.ndim != 3 or f.shape[2] != 2:
        raise ValueError(f"sem_targets(): expected (H, W, 2) flow, got {f.shape}")
    c, r = samples.pixel[:, 0].astype(np.int64), samples.pixel[:, 1].astype(np.int64)
    if len(c) and (r.max() >= f.shape[0] or c.max() >= f.shape[1]):
        raise ValueError(f"sem_targets(): flow {f.shape[:2]} smaller than the sampled image")
    return samples.pixel + f[r, c].astype(np.float64)


# ------------------------------------------------------------------------------ camera corrections
def camera_scales(camera: Camera) -> tuple:
    """(s_ω, s_τ) of :func:`camera_correction`: ω = s_ω q_ω (rad per px), τ = s_τ q_τ (metres per
    px); s_ω = 1/f_x, s_τ = d/f_x with d = ‖t‖ the distance from the camera centre to the world
    origin (the head centre, camera.py conventions; 1 m if the camera sits at the origin)."""
    d = float(np.linalg.norm(camera.t))
    return 1.0 / camera.fx, (d if d > 1e-6 else 1.0) / camera.fx


def camera_correction(q, camera: Camera):
    """The rigid correction (ΔR(ω), τ) of a view, in its OpenCV camera frame: X_c' = ΔR X_c + τ.

    q: 6 parameters (ω_px (3), τ_px (3)), either a numpy (6,) array or a differentiable
    ``mi.Float`` of width 6; ω = q[:3]/f_x radians (rotation vector), τ = q[3:]·d/f_x metres
    (:func:`camera_scales`), so one unit of q_ω,x/y or q_τ,x/y moves the image of the head centre
    by about 1 px, and q_ω,z / q_τ,z move a point r px from the principal point by r/f_x px:
    Adam's per-parameter steps (``Weights.camera_lr``) are then in image px for every component.
    ΔR = I + a[ω]× + b[ω]×², a = sin θ/θ, b = (1 − cos θ)/θ², θ = ‖ω‖; in Dr.Jit a and b are their
    Taylor series in θ² to θ⁶ (no square root, so the gradient at q = 0 is finite; relative error
    < 1e-9 for θ < 0.3 rad ≈ 17°, far beyond the few-degree corrections this is for).
    Returns (ΔR as 3 × 3 nested lists, τ as a 3-list) of ``mi.Float`` (Dr.Jit q) or
    ((3, 3), (3,)) float64 arrays (numpy q, exact sin/cos).
    """
    s_w, s_t = camera_scales(camera)
    if isinstance(q, np.ndarray) or isinstance(q, (list, tuple)):
        q = np.asarray(q, np.float64).reshape(6)
        w, tau = q[:3] * s_w, q[3:] * s_t
        th2 = float(w @ w)
        th = np.sqrt(th2)
        a = np.sin(th) / th if th > 1e-8 else 1.0 - th2 / 6
        b = (1 - np.cos(th)) / th2 if th > 1e-8 else 0.5 - th2 / 24
        K = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])
        return np.eye(3) + a * K + b * (K @ K), tau
    import drjit as dr
    mi = mitsuba()
    c = [dr.gather(mi.Float, q, mi.UInt32(i)) for i in range(6)]
    w, tau = [x * s_w for x in c[:3]], [x * s_t for x in c[3:]]
    th2 = w[0] * w[0] + w[1] * w[1] + w[2] * w[2]
    a = 1.0 - th2 / 6.0 + th2 * th2 / 120.0 - th2 * th2 * th2 / 5040.0
    b = 0.5 - th2 / 24.0 + th2 * th2 / 720.0 - th2 * th2 * th2 / 40320.0
    K = [[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]]
    R = [[(1.0 if i == j else 0.0) + a * K[i][j] + b * (w[i] * w[j] - (th2 if i == j else 0.0))
          for j in range(3)] for i in range(3)]
    return R, tau


def corrected_camera(camera: Camera, q) -> Camera:
    """``camera`` with the correction q (numpy (6,), :func:`camera_correction`) applied:
    R' = ΔR R, t' = ΔR t + τ (K, size unchanged)."""
    dR, tau = camera_correction(np.asarray(q, np.float64), camera)
    return Camera(camera.K, camera.width, camera.height, dR @ camera.R, dR @ camera.t + tau)


def head_motion(v, g, centre: np.ndarray, camera: Camera):
    """The rigid head motion of :attr:`Weights.head_lr`: v' = ΔR(ω)(v − c) + c + τ.

    v: flat ``mi.Float`` (3V,) positions (metres) or a numpy (V, 3) array; g: (6,) parameters
    (ω_px, τ_px), ``mi.Float`` or numpy, in the px units of :func:`camera_correction` for
    ``camera`` (the front view: one unit moves the head's image by about 1 px), ω and τ taken
    as world-frame vectors; centre: (3,) c, metres (the centroid of the start mesh). Returns v'
    in v's form."""
    dR, tau = camera_correction(g, camera)
    c = [float(x) for x in np.asarray(centre, np.float64).reshape(3)]
    if not isinstance(v, np.ndarray):
        import drjit as dr
        mi = mitsuba()
        p = dr.unravel(mi.Point3f, v)
        d = [p.x - c[0], p.y - c[1], p.z - c[2]]
        out = [dR[i][0] * d[0] + dR[i][1] * d[1] + dR[i][2] * d[2] + c[i] + tau[i] for i in range(3)]
        return dr.ravel(mi.Point3f(*out))
    x = np.asarray(v, np.float64)
    return (x - c) @ np.asarray(dR).T + np.asarray(c) + np.asarray(tau)


def camera_error(cam: Camera, ref: Camera, points: np.ndarray) -> dict:
    """How far ``cam`` is from ``ref`` (same frame): median / p95 distance (px) between the
    projections of ``points`` (N, 3) metres by both, the rotation angle of R_cam R_refᵀ (degrees)
    and the camera-centre distance (mm)."""
    p = np.asarray(points, np.float64)
    d = np.linalg.norm(cam.project(p) - ref.project(p), axis=1)
    c = np.clip((np.trace(cam.R @ ref.R.T) - 1) / 2, -1.0, 1.0)
    ctr = lambda k: -k.R.T @ k.t  # noqa: E731
    return {"median_px": round(float(np.nanmedian(d)), 3), "p95_px": round(float(np.nanpercentile(d, 95)), 3),
            "rotation_deg": round(float(np.degrees(np.arccos(c))), 4),
            "centre_mm": round(float(1e3 * np.linalg.norm(ctr(cam) - ctr(ref))), 3)}


def _camera_transform_points(p, camera: Camera, q):
    """X_c' = ΔR(q) (R X + t) + τ for a ``mi.Point3f`` p; returns the three ``mi.Float`` coordinates."""
    R, t = camera.R.tolist(), camera.t.tolist()  # Python floats: numpy scalars would convert p
    xc = [R[i][0] * p.x + R[i][1] * p.y + R[i][2] * p.z + t[i] for i in range(3)]
    if q is None:
        return xc
    dR, tau = camera_correction(q, camera)
    return [dR[i][0] * xc[0] + dR[i][1] * xc[1] + dR[i][2] * xc[2] + tau[i] for i in range(3)]


def _world_points_for_camera(p, camera: Camera, q):
    """The world points X' that ``camera`` sees where the corrected camera sees p:
    X' = Rᵀ(ΔR(R p + t) + τ − t) (``mi.Point3f``). Rendering X' with the uncorrected scene sensor
    equals rendering p with the corrected camera (same pinhole, emitted texture), and the
    gradient goes through the mesh, the path ``prb_projective`` differentiates (silhouettes
    included), not through the sensor."""
    mi = mitsuba()
    x = _camera_transform_points(p, camera, q)
    R, t = camera.R.tolist(), camera.t.tolist()
    y = [x[i] - t[i] for i in range(3)]
    return mi.Point3f(*(R[0][j] * y[0] + R[1][j] * y[1] + R[2][j] * y[2] for j in range(3)))


def project_dr(p, camera: Camera, q=None):
    """Ψ̃: world ``mi.Point3f`` → OpenCV pixels (u, v) as two ``mi.Float`` (pinhole, differentiable).

    q: optional ``mi.Float`` (6,) camera correction (:func:`camera_correction`): the points are
    projected by :func:`corrected_camera` (camera, q), differentiably in q."""
    x, y, z = _camera_transform_points(p, camera, q)
    return camera.fx * x / z + camera.cx, camera.fy * y / z + camera.cy


def L_sem(v, faces: np.ndarray, samples: SemSamples, camera: Camera, target_px: np.ndarray,
          q=None):
    """§4.3 L_sem^k(v) = 1/J Σ_j ‖Ψ̃(v_j) − target_j‖², v_j = Σ_c bary_jc v_{faces[face_j, c]}.

    v: flat ``mi.Float`` (3V,) welded positions, metres; faces: (F, 3) int32 welded faces;
    samples: :class:`SemSamples` of v^k; target_px: (J, 2) px, Ψ̃(v^k_j) + f_j (:func:`sem_targets`);
    q: optional ``mi.Float`` (6,) camera correction of this view (Ψ̃ by the corrected camera,
    :func:`project_dr`). Returns a ``mi.Float`` scalar in px² (0 when there are no samples).
    """
    import drjit as dr
    mi = mitsuba()
    tgt = np.asarray(target_px, np.float64)
    J = len(samples.face)
    if tgt.shape != (J, 2):
        raise ValueError(f"L_sem(): expected ({J}, 2) target_px, got {tgt.shape}")
    if J == 0:
        return mi.Float(0.0)
    corner = np.asarray(faces, np.int64)[samples.face]
    p = dr.zeros(mi.Point3f, J)
    for c in range(3):
        p += _points(v, corner[:, c]) * mi.Float(samples.bary[:, c])
    u, w = project_dr(p, camera, q)
    return dr.mean(dr.square(u - mi.Float(tgt[:, 0].astype(np.float32)))
                   + dr.square(w - mi.Float(tgt[:, 1].astype(np.float32))))


def L_xview(v, faces: np.ndarray, samples: SemSamples, points: np.ndarray, normals: np.ndarray,
            px_per_m: np.ndarray):
    """Cross-view parallax term (:mod:`mitsuface.cross_view`): 1/J Σ_i (s_i n_i·(v_i − X*_i))².

    v: flat ``mi.Float`` (3V,) welded positions, metres; faces: (F, 3) welded faces; samples: the
    J sample points (barycentric in v); points: (J, 3) m triangulated X*; normals: (J, 3) unit;
    px_per_m: (J,) s_i. Returns a ``mi.Float`` scalar, px² (0 without samples)."""
    return _L_xview_prepared(v, _xview_prepare(faces, samples, points, normals, px_per_m))


def _xview_prepare(faces: np.ndarray, samples: SemSamples, points, normals, px_per_m):
    """L_xview's constant arrays as Dr.Jit arrays, made once per :func:`refine_views` call (not
    every iteration): corner indices, barycentrics, X*, n, s; None without samples."""
    mi = mitsuba()
    J = len(samples.face)
    X, n, s = (np.asarray(a, np.float64) for a in (points, normals, px_per_m))
    if X.shape != (J, 3) or n.shape != (J, 3) or s.shape != (J,):
        raise ValueError(f"L_xview(): expected ({J}, 3) points and normals and ({J},) px_per_m, "
                         f"got {X.shape}, {n.shape}, {s.shape}")
    if J == 0:
        return None
    corner = np.asarray(faces, np.int64)[samples.face]
    f32 = lambda a: mi.Float(np.ascontiguousarray(a, np.float32))  # noqa: E731
    return ([mi.UInt32(np.ascontiguousarray(corner[:, c], np.uint32)) for c in range(3)],
            [f32(samples.bary[:, c]) for c in range(3)],
            mi.Point3f(*(f32(X[:, i]) for i in range(3))),
            mi.Vector3f(*(f32(n[:, i]) for i in range(3))), f32(s))


def _L_xview_prepared(v, prep):
    import drjit as dr
    mi = mitsuba()
    if prep is None:
        return mi.Float(0.0)
    idx, bary, X, n, s = prep
    p = dr.gather(mi.Point3f, v, idx[0]) * bary[0]
    for c in (1, 2):
        p += dr.gather(mi.Point3f, v, idx[c]) * bary[c]
    return dr.mean(dr.square(dr.dot(p - X, n) * s))


# ------------------------------------------------------------------------------ optimization
def render_index(mesh: Mesh) -> np.ndarray:
    """(3R,) uint32 indices into the flat welded positions for the flat render positions."""
    index, _, _ = mesh.split_for_render()
    return (3 * index.astype(np.int64)[:, None] + np.arange(3)).ravel().astype(np.uint32)


def refine_view(mesh: Mesh, texture: np.ndarray, camera: Camera, photo: np.ndarray,
                mask: np.ndarray, iters: int, weights: Weights = Weights(), spp: int = 8,
                seed: int = 0) -> RefineResult:
    """Single-view §4.4 optimization (no L_sem): :func:`refine_views` with one :class:`RefineView`.

    mesh:    initial :class:`Mesh` v⁰ (world, metres) with UVs; texture: (T, T, 3) float32
             surrogate texture of this view; camera: its :class:`Camera`; photo: (H, W, 3)
             float32 linear RGB I^R; mask: (H, W) bool foreground (i ∉ B); iters: Adam steps.
    """
    return refine_views(mesh, [RefineView(texture, camera, photo, mask)], iters, weights, spp, seed)


def _check_view(view: RefineView, k: int) -> None:
    cam = view.camera
    hw = (cam.height, cam.width)
    if np.asarray(view.photo).shape != hw + (3,):
        raise ValueError(f"refine_views(): view {k}: expected {hw + (3,)} photo, "
                         f"got {np.asarray(view.photo).shape}")
    if np.asarray(view.mask).shape != hw:
        raise ValueError(f"refine_views(): view {k}: expected {hw} mask, got {np.asarray(view.mask).shape}")
    if view.flow is not None and np.asarray(view.flow).shape != hw + (2,):
        raise ValueError(f"refine_views(): view {k}: expected {hw + (2,)} flow, "
                         f"got {np.asarray(view.flow).shape}")


def refine_views(mesh: Mesh, views, iters: int, weights: Weights = Weights(), spp: int = 8,
                 seed: int = 0, camera_fixed: int | None = 0, rest: Mesh | None = None,
                 laplace_weight: np.ndarray | None = None) -> RefineResult:
    """§4.4 multi-view optimization of one welded geometry v with Adam:

        E(v) = Σ_views [w_photo L_photo + w_sem L_sem^k + w_xview L_xview^k]
               + s (w_edge L_edge + w_laplace L_laplace)

    (s = number of views if ``weights.views_scale_regularizers`` else 1). Each view
    (:class:`RefineView`) gets its own scene, built once (:func:`mitsuface.scene.build_refine_scene`)
    with its surrogate texture and camera; every iteration gathers the render positions from the
    shared welded v (UV seams stay closed) and renders each view with seed
    ``seed + it + 1000·view``. L_sem (views with a flow) samples the start mesh = v^k once
    (:func:`sample_points`). Returns the refined mesh and a history with per-iteration
    ``L_photo`` and ``L_sem`` (summed over views), ``L_edge``, ``L_laplace``, ``E``, ``seconds``.

    Joint camera refinement (``weights.camera_lr > 0``): every view k but ``camera_fixed`` gets
    6 parameters q_k (zero at the start; :func:`camera_correction`: X_c' = ΔR(ω_k) X_c + τ_k in
    its camera frame), optimised by a second Adam (step ``camera_lr``, px) on the same E plus
    E_cam = camera_prior · Σ_k ‖q_k‖² (history ``L_camera`` = Σ_k ‖q_k‖², px²), the first
    ``weights.camera_warmup`` iterations with v held (cameras only). L_sem projects
    with the corrected camera (:func:`project_dr`); L_photo renders the view's mesh moved by the
    inverse correction (:func:`_world_points_for_camera`, equivalent to moving the sensor).
    Gauge: moving v and *every* camera by one rigid motion changes no term (L_edge and
    L_laplace are rigid-invariant), so one view — ``camera_fixed``, an index into ``views``, by
    default 0, the front view in :mod:`mitsuface.refine_run` — keeps its camera and defines the
    frame (None: every camera moves and only the prior pins the frame). A common scale of v and
    the other cameras' distances is left only to L_edge (edge lengths). Returns the cameras in
    :attr:`RefineResult.cameras` (the inputs when camera_lr = 0) and q in ``camera_q``.

    rest: the mesh L_edge and L_laplace compare v with (same topology as ``mesh``; None = ``mesh``
    itself, the pre-optimization mesh v^k of this call). The outer schedule may pass the start
    mesh v⁰ instead, so the regularizers hold the accumulated deformation of all outer
    iterations rather than only this one's (:attr:`mitsuface.refine_run.RefineConfig.regularize_to`).
    laplace_weight: optional (V,) per-vertex ω_i ≥ 0 of L_laplace (e.g. stiffer ears:
    :attr:`mitsuface.refine_run.RefineConfig.stiff_regions`); None = 1 everywhere.
    """
    import drjit as dr
    from mitsuface.scene import build_refine_scene
    mi = mitsuba()
    views = list(views)
    if iters < 0:
        raise ValueError(f"refine_views(): iters must be >= 0, got {iters}")
    if not views:
        raise ValueError("refine_views(): expected at least one view, got none")
    for k, view in enumerate(views):
        _check_view(view, k)
    if camera_fixed is not None and not 0 <= camera_fixed < len(views):
        raise ValueError(f"refine_views(): camera_fixed {camera_fixed} is not a view index "
                         f"(0..{len(views) - 1})")
    if weights.camera_warmup < 0:
        raise ValueError(f"refine_views(): camera_warmup must be >= 0, got {weights.camera_warmup}")
    if not (np.isfinite(weights.camera_lr) and weights.camera_lr >= 0
            and np.isfinite(weights.camera_prior) and weights.camera_prior >= 0):
        raise ValueError(f"refine_views(): camera_lr and camera_prior must be finite and >= 0, "
                         f"got {weights.camera_lr}, {weights.camera_prior}")
    scenes = [build_refine_scene(mesh, vw.texture, vw.camera, spp=spp) if weights.photo != 0
              else None for vw in views]
    params = [mi.traverse(sc) if sc is not None else None for sc in scenes]
    sem = []
    for vw in views:
        if vw.flow is None:
            sem.append(None)
            continue
        smp = sample_points(mesh, vw.camera, vw.sem_mask,
                            weights.sem_min_cos if weights.sem_min_cos > 0 else -1.0)
        sem.append((smp, sem_targets(smp, vw.flow)))
    idx = mi.UInt32(render_index(mesh))
    edges = mesh_edges(mesh.faces)
    ring = one_ring(mesh.faces, mesh.n_vertices)
    omega = None
    if laplace_weight is not None:
        lw = np.asarray(laplace_weight, np.float64)
        if lw.shape != (mesh.n_vertices,) or not (np.all(np.isfinite(lw)) and np.all(lw >= 0)):
            raise ValueError(f"refine_views(): laplace_weight must be ({mesh.n_vertices},) finite "
                             f"and >= 0, got shape {lw.shape}")
        omega = mi.Float(lw.astype(np.float32))
    if rest is not None and np.asarray(rest.vertices).shape != np.asarray(mesh.vertices).shape:
        raise ValueError(f"refine_views(): rest mesh has {np.asarray(rest.vertices).shape} "
                         f"vertices, expected {np.asarray(mesh.vertices).shape}")
    v_rest = np.asarray((mesh if rest is None else rest).vertices, np.float32)
    scale = mean_edge_length(v_rest, edges)
    s_reg = len(views) if weights.views_scale_regularizers else 1.0
    v0 = mi.Float(mesh.vertices.astype(np.float32).ravel())
    vr = v0 if rest is None else mi.Float(v_rest.ravel())
    if weights.largesteps > 0:
        ls = mi.ad.LargeSteps(v0, mi.UInt32(np.asarray(mesh.faces, np.uint32).ravel()),
                              weights.largesteps)
        opt = mi.ad.Adam(lr=weights.lr, uniform=True)
        opt["u"] = ls.to_differential(v0)
        positions = lambda: ls.from_differential(opt["u"])  # noqa: E731
    else:
        opt = mi.ad.Adam(lr=weights.lr)
        opt["v"] = mi.Float(mesh.vertices.astype(np.float32).ravel())
        positions = lambda: opt["v"]  # noqa: E731
    moving = [k for k in range(len(views)) if k != camera_fixed] if weights.camera_lr > 0 else []
    opt_cam = mi.ad.Adam(lr=weights.camera_lr) if moving else None
    for k in moving:
        opt_cam[f"q{k}"] = dr.zeros(mi.Float, 6)
    if weights.head_lr < 0 or not np.isfinite(weights.head_lr) or weights.head_warmup < 0:
        raise ValueError(f"refine_views(): head_lr and head_warmup must be >= 0, got "
                         f"{weights.head_lr}, {weights.head_warmup}")
    head_cam = views[camera_fixed if camera_fixed is not None else 0].camera
    centre = np.asarray(mesh.vertices, np.float64).mean(0)
    opt_head = mi.ad.Adam(lr=weights.head_lr) if weights.head_lr > 0 else None
    if opt_head is not None:
        opt_head["g"] = dr.zeros(mi.Float, 6)
    hist = {k: [] for k in ("L_photo", "L_sem", "L_edge", "L_laplace", "E", "seconds")}
    use_xview = weights.xview != 0 and any(vw.xview for vw in views)
    xprep = [[_xview_prepare(mesh.faces, *term) for term in vw.xview] if use_xview else []
             for vw in views]
    if use_xview:
        hist["L_xview"] = []
    if moving:
        hist["L_camera"] = []
    lr_multiplier(0, iters, weights.lr_final, weights.lr_decay_from)  # validates the two
    for it in range(iters):
        t0 = time.perf_counter()
        if weights.lr_final != 1.0:
            m = lr_multiplier(it, iters, weights.lr_final, weights.lr_decay_from)
            for o, lr0 in ((opt, weights.lr), (opt_cam, weights.camera_lr), (opt_head, weights.head_lr)):
                if o is not None:
                    o.set_learning_rate(dr.opaque(mi.Float, lr0 * m))
        hold = ((moving and it < weights.camera_warmup)
                or (opt_head is not None and it < weights.head_warmup))
        x = dr.detach(positions()) if hold else positions()
        v = x if opt_head is None else head_motion(x, opt_head["g"], centre, head_cam)
        pos = dr.gather(mi.Float, v, idx)
        photo_sum, sem_sum, cam_sum, xv_sum = (mi.Float(0.0) for _ in range(4))
        for k, (vw, sc, pr) in enumerate(zip(views, scenes, params)):
            q = opt_cam[f"q{k}"] if k in moving else None
            if q is not None:
                cam_sum += dr.sum(dr.square(q))
            if weights.photo != 0:
                pr[KEY] = pos if q is None else dr.ravel(_world_points_for_camera(
                    dr.unravel(mi.Point3f, pos), vw.camera, q))
                pr.update()
                img = mi.render(sc, pr, seed=seed + it + 1000 * k, spp=spp)
                photo_sum += L_photo(img, vw.photo, vw.mask)
            if sem[k] is not None:
                sem_sum += L_sem(v, mesh.faces, sem[k][0], vw.camera, sem[k][1], q)
            for prep in xprep[k]:
                xv_sum += _L_xview_prepared(v, prep)
        terms = {"L_photo": photo_sum, "L_sem": sem_sum, "L_edge": L_edge(x, vr, edges, scale),
                 "L_laplace": L_laplace(x, vr, ring, scale, omega)}
        E = (weights.photo * photo_sum + weights.sem * sem_sum
             + s_reg * (weights.edge * terms["L_edge"] + weights.laplace * terms["L_laplace"]))
        if moving:
            terms["L_camera"] = cam_sum
            E = E + weights.camera_prior * cam_sum
        if use_xview:
            terms["L_xview"] = xv_sum
            E = E + weights.xview * xv_sum
        dr.backward(E)
        if not hold:
            opt.step()
        if opt_cam is not None:
            opt_cam.step()
        if opt_head is not None:
            opt_head.step()
        for k, t in terms.items():
            hist[k].append(float(t[0]))
        hist["E"].append(float(E[0]))
        hist["seconds"].append(time.perf_counter() - t0)
    out = np.array(dr.detach(positions()), np.float32).reshape(-1, 3)
    if opt_head is not None:
        g = np.array(dr.detach(opt_head["g"]), np.float64)
        out = head_motion(out, g, centre, head_cam).astype(np.float32)
        s_w, s_t = camera_scales(head_cam)
        hist["head_motion"] = {"g_px": [round(float(x), 4) for x in g],
                               "rotation_deg": round(float(np.degrees(np.linalg.norm(g[:3]) * s_w)), 4),
                               "translation_mm": round(float(1e3 * np.linalg.norm(g[3:]) * s_t), 3)}
    qs = np.zeros((len(views), 6))
    for k in moving:
        qs[k] = np.array(dr.detach(opt_cam[f"q{k}"]), np.float64)
    cams = [corrected_camera(vw.camera, qs[k]) if k in moving else vw.camera
            for k, vw in enumerate(views)]
    return RefineResult(mesh.with_vertices(out), hist, cams, qs)


def refine_schedule(mesh: Mesh, views, outer: int, iters: int, weights: Weights = Weights(),
                    front: int = 0, realign=None, reflow=None, reproject=None, spp: int = 8,
                    seed: int = 0, remask=None, front_first: bool = True):
    """§4.4 outer schedule: outer iteration 0 refines with the front view only, later ones with
    all views; before every outer iteration but the first, each view used is updated by

        camera  = realign(mesh, view)     (rigid re-alignment, :class:`Camera`)
        flow    = reflow(mesh, view)      (f^k of the render of v^k, (H, W, 2) px or None)
        sem_mask = remask(mesh, view)     (L_sem sample pixels, (H, W) bool or None, e.g.
                                           boundary_band of the new render segmentation)
        texture = reproject(mesh, view)   (warp + project the photo, (T, T, 3) float32)

    in that order, each called with the current mesh and the view updated so far (None = keep).
    front_first=False uses all views from outer iteration 0 on (measured better in the
    truth-camera study, benchmarks/refine_multiview.py seed 2, two outer iterations of
    :data:`SEM_LARGESTEPS`: 0.528 mm all views vs 0.644 mm front first, template 0.834 mm).
    With ``weights.camera_lr > 0`` the front view's camera is held fixed (the gauge,
    :func:`refine_views`) and the other views continue from their refined cameras.
    views: list of :class:`RefineView`, ``views[front]`` the front view; outer ≥ 1 outer
    iterations of ``iters`` Adam steps (:func:`refine_views`). Returns ``(RefineResult, views)``,
    the result's history a list of the inner histories, views as last updated.
    """
    from dataclasses import replace
    views = list(views)
    if outer < 1:
        raise ValueError(f"refine_schedule(): outer must be >= 1, got {outer}")
    if not 0 <= front < len(views):
        raise ValueError(f"refine_schedule(): front {front} is not a view index (0..{len(views) - 1})")
    history = []
    for k in range(outer):
        used = [front] if (k == 0 and front_first) else list(range(len(views)))
        if k > 0:
            for i in used:
                if realign is not None:
                    views[i] = replace(views[i], camera=realign(mesh, views[i]))
                if reflow is not None:
                    views[i] = replace(views[i], flow=reflow(mesh, views[i]))
                if remask is not None:
                    views[i] = replace(views[i], sem_mask=remask(mesh, views[i]))
                if reproject is not None:
                    views[i] = replace(views[i], texture=reproject(mesh, views[i]))
        res = refine_views(mesh, [views[i] for i in used], iters, weights, spp, seed + 100000 * k,
                           camera_fixed=used.index(front) if front in used else 0)
        for j, i in enumerate(used):  # the jointly refined cameras (the same ones if camera_lr = 0)
            views[i] = replace(views[i], camera=res.cameras[j])
        mesh = res.mesh
        history.append(res.history)
    return RefineResult(mesh, {"outer": history}), views


def photo_loss(mesh: Mesh, texture: np.ndarray, camera: Camera, photo: np.ndarray,
               mask: np.ndarray, spp: int = 32, seed: int = 1000) -> float:
    """L_photo of ``mesh`` (no gradients), for before/after comparisons."""
    from mitsuface.scene import build_refine_scene
    mi = mitsuba()
    img = mi.render(build_refine_scene(mesh, texture, camera, spp=spp), seed=seed, spp=spp)
    return float(L_photo(img, photo, mask)[0])
