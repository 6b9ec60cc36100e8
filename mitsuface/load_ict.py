"""Build a rigged :class:`~mitsuface.types.Template` from an ICT-FaceKit (Light) folder.

The folder holds ``generic_neutral_mesh.obj`` (centimetres, UDIM-style UV tiles, materials),
``ict_facekit_deltas.npz`` (neutral, 100 identity and 53 expression deltas, centimetres) and
``vertex_indices.json`` (68 Multi-PIE landmark vertex ids). Nothing from it is copied into the
repository; the built Template is cached under ``assets_dir()/templates``.

What the builder does (all choices documented here, see ``BUILDER_VERSION``):

* **Geometry**: quads split into triangles ``(a, b, c), (a, c, d)`` (orientation kept: CCW
  seen from outside). Kept: face, back head and neck, mouth socket, eye sockets, gums and
  tongue, teeth, sclera and iris. Dropped: lacrimal fluid, eye blend, eye occlusion and
  eyelashes (thin transparent shells); their vertices are removed from mesh and bases.
  Units cm → m. ICT is already +Y up with the face looking along +Z (nose tip has the
  largest z; landmark 0, the subject's right jaw, has x < 0, so +X is the subject's left).
* **Head joint / origin**: the point midway between the two ear centres, where an ear centre is
  landmark 0 (resp. 16) — the upper jaw-contour point at the ear's front attachment — moved
  2.8 cm down and 3.3 cm back (the centroid of the ICT ear geometry). The mesh is translated so
  this point is the origin.
* **UVs**: ICT's tiles (face u∈[0,1], back head [1,2], gums [2,3], teeth [3,4], each eye
  material [0,1]) are packed into one [0,1]² atlas: face at (0, .25) size .75; back head,
  gums, teeth stacked in the right column (size .25); sclera/iris left/right along the bottom.
* **Regions** (:data:`~mitsuface.types.REGION_NAMES`): from materials and vertex ranges (eyes,
  mouth interior = mouth socket + gums/tongue + teeth, eye sockets → eye regions), then on the
  face/head skin, in priority order: ears (ellipsoid around each ear centre), skin behind the
  ears (a larger ellipse on the back head: it slides with the jaw), lips (inside
  the outer lip contour 48–59 in face-UV space, split upper/lower at the mid-mouth line),
  nose (frontal polygon through landmarks 27–35 widened at the alae), brows (within 0.75 cm
  of the brow landmark polylines 17–21 / 22–26 shifted 0.35 cm down), neck (face UV below
  the jaw contour 4–12; back head below a nape hairline rising from jaw-angle height at the
  back to ear-centre height behind the ears), scalp (back head above it,
  face above the hairline = brow height + 5.5 cm), skin otherwise.
* **Skeleton** (identity orientations): ``neck`` (root, 9 cm below and 1.5 cm behind the head
  joint), ``head``, ``jaw`` (0.5 cm below and 0.5 cm in front of the head joint, just below the
  temporomandibular joints: a rotation about X there reproduces ``jawOpen`` to 5.1 mm rms on the
  strongly moving vertices, against 4.8 mm for the best-fitting pivot, which lies 1.6 cm behind
  the ear centre), ``eye_left``/``eye_right`` (sphere fit of each sclera).
* **Skin weights**: sclera/iris → eye joint; jaw weight = ``|jawOpen delta| / q``, clipped to 1,
  with q the 95th percentile over the vertices moving more than half the maximum; neck weight
  ramps linearly from 0 at 4 cm below the head joint to 1 at the neck joint height; the rest
  → head. Rows sum to 1.
* **Albedo**: a procedural per-part colour rasterized into the 1024² atlas (cv2.fillPoly),
  gaps filled with the nearest part colour; (H, W, 3) float32 linear RGB, top row first.
"""
from __future__ import annotations

import hashlib
import json
import os
import time
import zipfile
from pathlib import Path

import cv2
import numpy as np
from scipy import ndimage

from mitsuface.assets import assets_dir
from mitsuface.errors import InputError
from mitsuface.template_io import load_template_npz, save_template_npz
from mitsuface.types import REGION_NAMES, Mesh, Skeleton, Template

BUILDER_VERSION = 1
OBJ_NAME = "generic_neutral_mesh.obj"
NPZ_NAME = "ict_facekit_deltas.npz"
JSON_NAME = "vertex_indices.json"
ALBEDO_SIZE = 1024
CM = 0.01  # metres per centimetre

#: Materials kept, with their slot in the packed atlas: (u0, v0, size) and source tile.
_ATLAS = {
    "M_Face": ((0.00, 0.25, 0.75), 0), "M_BackHead": ((0.75, 0.75, 0.25), 1),
    "M_GumsTongue": ((0.75, 0.50, 0.25), 2), "M_Teeth": ((0.75, 0.25, 0.25), 3),
    "M_ScleraLeft": ((0.00, 0.00, 0.25), 0), "M_IrisLeft": ((0.25, 0.00, 0.25), 0),
    "M_ScleraRight": ((0.50, 0.00, 0.25), 0), "M_IrisRight": ((0.75, 0.00, 0.25), 0),
}
_DROPPED = ("M_LacrimalFluid", "M_EyeBlend", "M_EyeOcclusion", "M_EyeLashes")
#: ICT vertex ranges (inclusive start, exclusive end) of the back-head material's parts.
_MOUTH_SOCKET = (11248, 13294)
_EYE_SOCKETS = (13294, 14062)

#: Albedo parts: linear RGB.
_COLOURS = {
    "skin": (0.60, 0.36, 0.27), "scalp": (0.10, 0.065, 0.045), "lip": (0.52, 0.19, 0.17),
    "brow": (0.09, 0.055, 0.04), "mouth": (0.30, 0.07, 0.06), "gums": (0.50, 0.15, 0.14),
    "teeth": (0.75, 0.72, 0.62), "sclera": (0.80, 0.78, 0.74), "iris": (0.06, 0.04, 0.03),
    "socket": (0.40, 0.16, 0.14),
}


# ----------------------------------------------------------------------------------- input
def _fail(path, problem) -> InputError:
    return InputError(f"load_ict(): '{path}' {problem}")


def _read_obj(path: Path):
    """Parse the OBJ: returns (V, 3) cm positions, (T, 2) uv, list of polygons (v ids, vt ids),
    and (P,) material name per polygon."""
    if not path.is_file():
        raise _fail(path, "is missing")
    try:
        text = path.read_text(encoding="utf-8", errors="strict")
        v, vt, polys, mats, cur = [], [], [], [], None
        for line in text.splitlines():
            if line.startswith("v "):
                v.append(line.split()[1:4])
            elif line.startswith("vt "):
                vt.append(line.split()[1:3])
            elif line.startswith("usemtl"):
                cur = line.split()[1]
            elif line.startswith("f "):
                corners = [c.split("/") for c in line.split()[1:]]
                polys.append(([int(c[0]) - 1 for c in corners], [int(c[1]) - 1 for c in corners]))
                mats.append(cur)
        V = np.array(v, np.float64)
        T = np.array(vt, np.float64)
    except (ValueError, IndexError, UnicodeDecodeError) as e:
        raise _fail(path, f"is corrupt: {e}") from None
    if V.ndim != 2 or V.shape[1:] != (3,) or T.ndim != 2 or T.shape[1:] != (2,) or not polys:
        raise _fail(path, f"is corrupt: {len(v)} vertices, {len(vt)} uvs, {len(polys)} faces")
    missing = [m for m in _ATLAS if m not in set(mats)]
    if missing:
        raise _fail(path, f"lacks material(s) {', '.join(missing)}")
    return V, T, polys, np.array(mats, dtype=object)


def _read_npz(path: Path, n_vertices: int):
    if not path.is_file():
        raise _fail(path, "is missing")
    want = {"neutral": (n_vertices, 3), "identity": (None, n_vertices, 3),
            "expression": (None, n_vertices, 3), "expression_names": (None,)}
    try:
        with np.load(path, allow_pickle=False) as z:
            miss = [k for k in want if k not in z.files]
            if miss:
                raise _fail(path, f"lacks array(s) {', '.join(miss)}")
            a = {k: z[k] for k in want}
    except InputError:
        raise
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as e:
        raise _fail(path, f"is unreadable or truncated: {e}") from None
    for k, shape in want.items():
        got = a[k].shape
        if len(got) != len(shape) or any(s is not None and g != s for g, s in zip(got, shape)):
            raise _fail(path, f"array '{k}' has shape {got}, expected "
                              f"{tuple('*' if s is None else s for s in shape)}")
    if a["expression_names"].shape[0] != a["expression"].shape[0]:
        raise _fail(path, f"has {a['expression'].shape[0]} expressions but "
                          f"{a['expression_names'].shape[0]} names")
    if "jawOpen" not in set(a["expression_names"].tolist()):
        raise _fail(path, "has no 'jawOpen' expression")
    return a


def _read_landmarks(path: Path, n_vertices: int) -> np.ndarray:
    if not path.is_file():
        raise _fail(path, "is missing")
    try:
        lm = np.asarray(json.loads(path.read_text())["idx_to_landmark_verts"], np.int64)
    except (ValueError, KeyError, TypeError) as e:
        raise _fail(path, f"is corrupt: {e}") from None
    if lm.shape != (68,) or lm.min() < 0 or lm.max() >= n_vertices:
        raise _fail(path, f"idx_to_landmark_verts must be 68 vertex ids < {n_vertices}, "
                          f"got shape {lm.shape}")
    return lm


# -------------------------------------------------------------------------------- geometry
def _triangulate(polys, mats):
    """Fan-triangulate polygons; returns (F, 3) v ids, (F, 3) vt ids, (F,) material names."""
    f, ft, fm = [], [], []
    for (vi, ti), m in zip(polys, mats):
        for k in range(1, len(vi) - 1):
            f.append((vi[0], vi[k], vi[k + 1]))
            ft.append((ti[0], ti[k], ti[k + 1]))
            fm.append(m)
    return np.array(f, np.int64), np.array(ft, np.int64), np.array(fm, dtype=object)


def _pack_uv(T, ft, fm):
    """Re-index per-corner UVs per material and place each material's tile in the atlas."""
    slot = np.array([list(_ATLAS).index(m) for m in fm])
    key = slot[:, None] * len(T) + ft
    uniq, inv = np.unique(key.reshape(-1), return_inverse=True)
    s, t = uniq // len(T), uniq % len(T)
    uv = T[t].copy()
    for i, ((u0, v0, size), tile) in enumerate(_ATLAS.values()):
        sel = s == i
        uv[sel, 0] = u0 + size * np.clip(uv[sel, 0] - tile, 0.0, 1.0)
        uv[sel, 1] = v0 + size * np.clip(uv[sel, 1], 0.0, 1.0)
    return uv.astype(np.float32), inv.reshape(-1, 3).astype(np.int32)


def _sphere_fit(p):
    """Least-squares sphere through points (N, 3): returns centre (3,), radius."""
    A = np.c_[2 * p, np.ones(len(p))]
    x, *_ = np.linalg.lstsq(A, (p ** 2).sum(1), rcond=None)
    c = x[:3]
    return c, float(np.sqrt(x[3] + c @ c))


# --------------------------------------------------------------------------------- regions
def _point_in_poly(pts, poly):
    """(N, 2) points inside the closed polygon (M, 2) (even-odd rule)."""
    x, y = pts[:, 0:1], pts[:, 1:2]
    x0, y0 = poly[:, 0], poly[:, 1]
    x1, y1 = np.roll(x0, -1), np.roll(y0, -1)
    cross = (y0 > y) != (y1 > y)
    with np.errstate(divide="ignore", invalid="ignore"):
        xi = x0 + (y - y0) * (x1 - x0) / (y1 - y0)
    return ((cross & (x < xi)).sum(1) % 2) == 1


def _dist_to_polyline(pts, line):
    """(N,) distance from (N, D) points to the polyline (M, D)."""
    best = np.full(len(pts), np.inf)
    for a, b in zip(line[:-1], line[1:]):
        ab = b - a
        t = np.clip(((pts - a) @ ab) / (ab @ ab), 0.0, 1.0)
        best = np.minimum(best, np.linalg.norm(pts - (a + t[:, None] * ab), axis=1))
    return best


def _label_regions(V, f, fm, face_uv_px, lm, ear_c):
    """(F,) int16 region ids and (F,) albedo part names. V in cm (original frame),
    face_uv_px: (F, 2) centroid in the ICT face tile's UV (only meaningful for M_Face)."""
    R = {n: i for i, n in enumerate(REGION_NAMES)}
    n = len(f)
    region = np.full(n, R["skin"], np.int16)
    part = np.full(n, "skin", dtype=object)
    c = V[f].mean(1)                         # (F, 3) centroids, cm
    vmax = f.max(1)
    is_face, is_back = fm == "M_Face", fm == "M_BackHead"
    L = V[lm]
    # face-tile UV of landmarks: the face tile is a proper unwrap of the whole front.
    lm_uv = face_uv_px["landmarks"]
    cuv = face_uv_px["centroids"]

    # --- materials and vertex ranges
    for m, (reg, p) in {"M_ScleraLeft": ("eye_left", "sclera"), "M_IrisLeft": ("eye_left", "iris"),
                        "M_ScleraRight": ("eye_right", "sclera"),
                        "M_IrisRight": ("eye_right", "iris"),
                        "M_GumsTongue": ("mouth_interior", "gums"),
                        "M_Teeth": ("mouth_interior", "teeth")}.items():
        region[fm == m], part[fm == m] = R[reg], p
    sock_m = is_back & (vmax >= _MOUTH_SOCKET[0]) & (vmax < _MOUTH_SOCKET[1])
    sock_e = is_back & (vmax >= _EYE_SOCKETS[0]) & (vmax < _EYE_SOCKETS[1])
    region[sock_m], part[sock_m] = R["mouth_interior"], "mouth"
    region[sock_e & (c[:, 0] >= 0)], region[sock_e & (c[:, 0] < 0)] = R["eye_left"], R["eye_right"]
    part[sock_e] = "socket"
    outer = (is_face | is_back) & ~sock_m & ~sock_e   # the visible skin surface
    free = outer.copy()

    def assign(mask, reg, p):
        mask = mask & free
        region[mask], part[mask] = R[reg], p
        free[mask] = False

    # --- ears: ellipsoid around each ear centre (semi-axes y 3.6 cm, z 2.3 cm), lateral side
    for s in (1, -1):
        e = ear_c * np.array([s, 1, 1])
        q = ((c[:, 1] - e[1]) / 3.6) ** 2 + ((c[:, 2] - e[2]) / 2.3) ** 2
        assign((q < 1) & (s * c[:, 0] > abs(e[0]) - 1.4), "ears", "skin")
    # hairless skin behind the ears (it slides with the jaw): a larger ellipse, back head only
    for s in (1, -1):
        q = ((c[:, 1] - ear_c[1]) / 4.2) ** 2 + ((c[:, 2] - ear_c[2]) / 5.0) ** 2
        assign(is_back & (q < 1) & (s * c[:, 0] > abs(ear_c[0]) - 3.0), "skin", "skin")
    # --- lips in face UV: outer contour 48..59; mid-mouth line splits upper / lower
    fu = is_face
    inside = np.zeros(n, bool)
    inside[fu] = _point_in_poly(cuv[fu], lm_uv[48:60])
    mid = np.array([lm_uv[48], lm_uv[60], (lm_uv[61] + lm_uv[67]) / 2, (lm_uv[62] + lm_uv[66]) / 2,
                    (lm_uv[63] + lm_uv[65]) / 2, lm_uv[64], lm_uv[54]])
    v_mid = np.interp(cuv[:, 0], mid[:, 0], mid[:, 1])
    assign(inside & (cuv[:, 1] >= v_mid), "upper_lip", "lip")
    assign(inside & (cuv[:, 1] < v_mid), "lower_lip", "lip")
    # --- eyes: face faces inside the eye contours (the eyelid margin), by face UV
    for reg, ids in (("eye_right", slice(36, 42)), ("eye_left", slice(42, 48))):
        m = np.zeros(n, bool)
        m[fu] = _point_in_poly(cuv[fu], lm_uv[ids])
        assign(m, reg, "socket")
    # --- nose: frontal (x, y) polygon; the face is a height field there
    top, tip, base = L[27], L[30], L[33]
    half = [(top[1], 0.9), (L[29][1], 1.1), (tip[1], 1.9), (L[31][1] + 0.3, 2.0)]
    right = [(-w, y) for y, w in half]
    poly = np.array(right + [(L[31][0] - 0.5, L[31][1]), tuple(L[31][:2]), tuple(L[32][:2]),
                             tuple(base[:2]), tuple(L[34][:2]), tuple(L[35][:2]),
                             (L[35][0] + 0.5, L[35][1])] + [(w, y) for y, w in half[::-1]])
    m = np.zeros(n, bool)
    m[fu] = _point_in_poly(c[fu][:, :2], poly) & (c[fu][:, 2] > L[39][2] - 1.0)
    assign(m, "nose", "skin")
    # --- brows: distance to the landmark polylines, shifted down to the brow's middle
    for reg, ids in (("brow_right", slice(17, 22)), ("brow_left", slice(22, 27))):
        line = L[ids] - np.array([0, 0.35, 0])
        assign(fu & (_dist_to_polyline(c, line) < 0.75), reg, "brow")
    # --- neck: face UV below the jaw contour 4..12 (extended flat to the tile edges)
    jaw = np.r_[[[-1.0, lm_uv[4][1]]], lm_uv[4:13], [[2.0, lm_uv[12][1]]]]
    v_jaw = np.interp(cuv[:, 0], jaw[:, 0], jaw[:, 1])
    assign(fu & (cuv[:, 1] < v_jaw), "neck", "skin")
    # back head: the nape hairline rises from jaw-angle height at the back of the skull to
    # ear-centre height 3 cm behind the ear centre (skin there slides with the jaw)
    y_angle = (L[4][1] + L[12][1]) / 2
    y_hairline = np.interp(c[:, 2] - ear_c[2], [-7.0, -3.0], [y_angle, ear_c[1]])
    assign(is_back & (c[:, 1] < y_hairline), "neck", "skin")
    # --- scalp: back head above the jaw angle; forehead above the hairline
    assign(is_back, "scalp", "scalp")
    y_hair = L[17:27, 1].max() + 5.5
    assign(fu & (c[:, 1] > y_hair), "scalp", "scalp")
    return region, part


# ----------------------------------------------------------------------------------- albedo
def _rasterize_albedo(uv, face_uv, part, size=ALBEDO_SIZE):
    """(size, size, 3) float32 linear RGB: each face filled with its part colour in UV space,
    texels no face covers take the nearest covered texel's colour."""
    names = list(_COLOURS)
    label = np.full((size, size), 255, np.uint8)
    px = np.empty_like(uv, dtype=np.float64)
    px[:, 0] = uv[:, 0] * size - 0.5
    px[:, 1] = (1.0 - uv[:, 1]) * size - 0.5
    pts = np.round(px[face_uv] * 16).astype(np.int32)       # (F, 3, 2), 4 bits sub-pixel
    for i, nm in enumerate(names):
        sel = part == nm
        if sel.any():
            cv2.fillPoly(label, list(pts[sel]), int(i), lineType=cv2.LINE_8, shift=4)
    empty = label == 255
    if empty.any():
        idx = ndimage.distance_transform_edt(empty, return_distances=False, return_indices=True)
        label = label[idx[0], idx[1]]
    table = np.array([_COLOURS[nm] for nm in names], np.float32)
    return table[label]


# ------------------------------------------------------------------------------------ build
def build_ict(folder) -> Template:
    """Build the ICT Template from ``folder`` (no cache). See the module docstring."""
    folder = Path(folder)
    t0 = time.perf_counter()
    if not folder.is_dir():
        raise InputError(f"load_ict(): folder '{folder}' does not exist")
    V0, T0, polys, pmats = _read_obj(folder / OBJ_NAME)
    data = _read_npz(folder / NPZ_NAME, len(V0))
    lm = _read_landmarks(folder / JSON_NAME, len(V0))
    f, ft, fm = _triangulate(polys, pmats)
    if f.min() < 0 or f.max() >= len(V0) or ft.min() < 0 or ft.max() >= len(T0):
        raise _fail(folder / OBJ_NAME, "is corrupt: face index out of range")
    unknown = set(fm) - set(_ATLAS) - set(_DROPPED)
    if unknown:
        raise _fail(folder / OBJ_NAME, f"has unexpected material(s) {', '.join(sorted(unknown))}")
    keep = np.isin(fm, list(_ATLAS))
    f, ft, fm = f[keep], ft[keep], fm[keep]

    V = data["neutral"].astype(np.float64)                  # cm, original frame
    names = [str(s) for s in data["expression_names"]]
    d_jaw = data["expression"][names.index("jawOpen")].astype(np.float64)

    # face-tile UVs of landmarks and face centroids (for the region rules)
    face_sel = fm == "M_Face"
    vt_of_v = np.full(len(V), -1)
    vt_of_v[f[face_sel].reshape(-1)] = ft[face_sel].reshape(-1)
    if (vt_of_v[lm] < 0).any():
        raise _fail(folder / JSON_NAME, "has landmarks off the M_Face surface")
    lm_uv = T0[vt_of_v[lm]]
    cuv = T0[ft].mean(1)

    # joints (cm, original frame)
    L = V[lm]
    ear_c = np.array([(L[16][0] - L[0][0]) / 2 + 0.2, (L[0][1] + L[16][1]) / 2 - 2.8,
                      (L[0][2] + L[16][2]) / 2 - 3.3])
    head = np.array([0.0, ear_c[1], ear_c[2]])
    eyes = {}
    for side, m in (("eye_left", "M_ScleraLeft"), ("eye_right", "M_ScleraRight")):
        eyes[side], _ = _sphere_fit(V[np.unique(f[fm == m])])
    jaw = head + np.array([0.0, -0.5, 0.5])
    neck = head + np.array([0.0, -9.0, -1.5])
    names_j = ("neck", "head", "jaw", "eye_left", "eye_right")
    parents = np.array([-1, 0, 1, 1, 1], np.int32)
    pos_cm = np.stack([neck, head, jaw, eyes["eye_left"], eyes["eye_right"]])

    region, part = _label_regions(V, f, fm, {"landmarks": lm_uv, "centroids": cuv}, lm, ear_c)

    # drop the vertices only the removed shells used, and re-index
    used = np.zeros(len(V), bool)
    used[f.reshape(-1)] = True
    remap = np.cumsum(used) - 1
    f = remap[f]

    # skin weights
    Vu = V[used]
    W = np.zeros((len(Vu), len(names_j)), np.float64)
    mag = np.linalg.norm(d_jaw[used], axis=1)
    q = np.percentile(mag[mag > 0.5 * mag.max()], 95)
    w_jaw = np.clip(mag / q, 0.0, 1.0)
    w_neck = np.clip((head[1] - 4.0 - Vu[:, 1]) / (head[1] - 4.0 - neck[1]), 0.0, 1.0)
    w_neck *= 1.0 - w_jaw
    W[:, 2], W[:, 0] = w_jaw, w_neck
    W[:, 1] = 1.0 - w_jaw - w_neck
    for j, m in ((3, ("M_ScleraLeft", "M_IrisLeft")), (4, ("M_ScleraRight", "M_IrisRight"))):
        ids = np.unique(f[np.isin(fm, m)])
        W[ids] = 0.0
        W[ids, j] = 1.0

    uv, face_uv = _pack_uv(T0, ft, fm)
    albedo = _rasterize_albedo(uv, face_uv, part)

    to_m = lambda x: ((x - head) * CM).astype(np.float32)  # noqa: E731
    mesh = Mesh(to_m(Vu), f.astype(np.int32), uv, face_uv)
    K = data["identity"].shape[0]
    info = {"source": "ICT-FaceKit Light (MIT)", "folder": str(folder.resolve()),
            "builder_version": BUILDER_VERSION, "units": "m",
            "head_joint_in_source_cm": head.round(4).tolist(),
            "dropped_materials": list(_DROPPED),
            "landmark_vertices": remap[lm].astype(int).tolist(), "build_seconds": 0.0}
    tpl = Template(
        name="ict-facekit", mesh=mesh, region=region.astype(np.int16), region_names=REGION_NAMES,
        identity_names=tuple(f"identity_{i:03d}" for i in range(K)),
        identity_basis=(data["identity"][:, used] * CM).astype(np.float32),
        expression_names=tuple(names),
        expression_basis=(data["expression"][:, used] * CM).astype(np.float32),
        skeleton=Skeleton(names_j, parents, to_m(pos_cm),
                          np.repeat(np.eye(3, dtype=np.float32)[None], len(names_j), 0)),
        skin_weights=W.astype(np.float32), albedo=albedo, info=info)
    info["build_seconds"] = round(time.perf_counter() - t0, 3)
    return tpl


def _cache_key(folder: Path) -> str:
    h = hashlib.sha256(f"ict-builder-{BUILDER_VERSION}".encode())
    for name in (OBJ_NAME, NPZ_NAME, JSON_NAME):
        st = (folder / name).stat()
        h.update(f"{name}:{st.st_size}:{st.st_mtime_ns};".encode())
    return h.hexdigest()[:16]


def cache_path(folder) -> Path:
    """Where the built Template for ``folder`` is (or will be) cached."""
    return assets_dir() / "templates" / f"ict-{_cache_key(Path(folder))}.npz"


def load_ict(folder) -> Template:
    """ICT-FaceKit Template for ``folder``, built once and cached (see :func:`build_ict`).

    Raises :class:`~mitsuface.errors.InputError` (one line naming the file) for a missing
    folder or file, a corrupt OBJ/JSON, a truncated npz or mismatched shapes.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise InputError(f"load_ict(): folder '{folder}' does not exist")
    for name in (OBJ_NAME, NPZ_NAME, JSON_NAME):
        if not (folder / name).is_file():
            raise _fail(folder / name, "is missing")
    path = cache_path(folder)
    if path.is_file():
        try:
            return load_template_npz(path)
        except InputError:
            pass  # stale or damaged cache: rebuild below
    tpl = build_ict(folder)
    try:
        save_template_npz(tpl, path)
    except OSError:
        pass  # read-only cache location: still return the built template
    return tpl


def default_folder() -> Path:
    """``$MITSUFACE_ICT`` if set, else ``../shared/ict-facekit`` next to the repository."""
    env = os.environ.get("MITSUFACE_ICT")
    return Path(env) if env else Path(__file__).resolve().parents[2] / "shared" / "ict-facekit"
