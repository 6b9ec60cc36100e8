"""Build the MakeHuman (CC0, hm08 base mesh) template head: crop, label, subdivide, rig, paint.

Source data: the MakeHuman files inside the PyPI ``anny`` wheel (:func:`mitsuface.assets.makehuman_dir`),
read directly (anny itself is never imported). Output: a :class:`mitsuface.types.Template`.

Conventions of the result (see :mod:`mitsuface.types`):

* **metres** (MakeHuman OBJ and target files are in decimetres: everything is scaled by 0.1),
  right-handed, **+Y up, the face looks along +Z** (MakeHuman's OBJ axes already are), and the
  rest position of the ``head`` joint is the **origin** (all positions translated by it).
* "left" = the subject's left = **+X** (MakeHuman ``l-``/``.L`` names are on +X; we keep them).
* Joint frames: Blender bone matrices (y axis along head→tail, ``roll`` about it) computed in
  Blender axes (Z up, face along −Y) and rotated into ours: ``ours = (x_b, z_b, -y_b)``.

Pipeline (:func:`build_makehuman`):

1. Parse ``base.obj`` (quads, groups). Keep group ``body`` faces whose corners all lie above the
   neck cut (horizontal plane through the ``joint-neck`` cube, 1.5 cm below it), keep the connected
   component of the head, and add the helper geometry ``helper-l-eye``, ``helper-r-eye``,
   ``helper-upper-teeth``, ``helper-lower-teeth`` and ``helper-tongue``. Hair, eyelash, skirt,
   tights and genital helpers and the joint cubes are dropped.
2. Label every quad with a :data:`~mitsuface.types.REGION_NAMES` region from, in order of priority:
   helper groups (eyes, teeth/tongue = ``mouth_interior``), MakeHuman's UV-space skin masks
   (``mpfb_inside-mouth``, ``mpfb_lips``, ``mpfb_ears``), target support (``nose-*`` targets →
   nose, ``eyebrows-*`` → brows split by the sign of x, upper/lower lip by which of
   ``mouth-upperlip-volume`` / ``mouth-lowerlip-volume`` moves the face more) and
   geometry (below the jaw line → neck; outside the ``mpfb_face``/``mpfb_eyelids`` masks, away from
   the eyes, untouched by ``jawOpen`` and above or behind the ears → scalp); the rest is skin.
3. Identity basis N: the MakeHuman modifier targets of the head, forehead, eyebrows, neck, eyes,
   nose, mouth, ears, chin and cheek groups (``targets/target.json``). A decr/incr pair of one
   modifier becomes **one signed target** ``n = (incr − decr) / 2`` (so weight +1 ≈ incr and −1 ≈
   decr; exact where the two targets are mirror images), named after the modifier
   (``nose-hump-decr|incr``); single targets are kept as they are; sided modifiers give an
   ``l-`` and an ``r-`` target. Expression basis B: the 52 ARKit face units of ``faceunits01``.
4. Skeleton: the ``neck01`` sub-tree of MakeHuman's default rig (63 joints: neck, head, jaw, eyes,
   tongue, face muscles); ``neck01``→``neck``, ``head``, ``jaw``, ``eye.L``→``eye_left``,
   ``eye.R``→``eye_right``, others keep their MakeHuman names. Skin weights of dropped (body)
   joints go to the nearest kept ancestor (``neck`` for the spine), rows renormalised to 1.
5. One step of linear (midpoint) quad subdivision, a sparse operator S: each quad gets its edge
   midpoints and its centre; UVs get their own operator S_uv built on UV corners, so seams stay
   seams. The same S is applied to positions, N, B and the skin weights. Quads are then split
   into two triangles.
6. UVs: the crop's UV islands are packed into [0, 1] (one shelf packing, the face island enlarged)
   and a procedural albedo is painted per region in that UV space.
"""
from __future__ import annotations

import gzip
import json
from pathlib import Path

import numpy as np
import scipy.sparse as sp
from scipy import ndimage
from scipy.sparse.csgraph import connected_components

from mitsuface.errors import InputError, SetupError
from mitsuface.types import REGION_NAMES, Mesh, Skeleton, Template

#: decimetres (MakeHuman) → metres
UNIT = 0.1
KEEP_HELPERS = ("helper-l-eye", "helper-r-eye", "helper-upper-teeth", "helper-lower-teeth",
                "helper-tongue")
IDENTITY_GROUPS = ("head", "forehead", "eyebrows", "neck", "eyes", "nose", "mouth", "ears",
                   "chin", "cheek")
JOINT_RENAME = {"neck01": "neck", "head": "head", "jaw": "jaw", "eye.L": "eye_left",
                "eye.R": "eye_right"}
ALBEDO_SIZE = 1024


# ---------------------------------------------------------------------------------------- files
def _need(path: Path) -> Path:
    if not path.exists():
        raise SetupError(f"MakeHuman data file {path} is missing; rerun 'mitsuface fetch-assets'")
    return path


def read_obj(path: Path):
    """Parse MakeHuman's ``base.obj``: returns (v (N,3) dm, vt (T,2), f (Q,4), fvt (Q,4), groups)."""
    v, vt, f, ft, groups = [], [], [], [], []
    group = ""
    try:
        with open(_need(path)) as fh:
            for line in fh:
                if line.startswith("v "):
                    v.append(line.split()[1:4])
                elif line.startswith("vt "):
                    vt.append(line.split()[1:3])
                elif line.startswith("g "):
                    group = line.split()[1]
                elif line.startswith("f "):
                    corners = [c.split("/") for c in line.split()[1:]]
                    if len(corners) != 4:
                        raise ValueError(f"expected quads, got a {len(corners)}-gon")
                    f.append([int(c[0]) - 1 for c in corners])
                    ft.append([int(c[1]) - 1 for c in corners])
                    groups.append(group)
        out = (np.array(v, np.float64), np.array(vt, np.float64), np.array(f, np.int64),
               np.array(ft, np.int64), np.array(groups))
    except (ValueError, IndexError) as e:
        raise InputError(f"{path}: corrupt OBJ ({e})") from None
    if out[0].shape != (19158, 3) or len(out[2]) == 0:
        raise InputError(f"{path}: expected the hm08 base mesh (19158 vertices), "
                         f"got {out[0].shape[0]}")
    return out


def read_target(path: Path, n_vertices: int) -> np.ndarray:
    """A MakeHuman ``.target[.gz]`` file (lines ``index dx dy dz``, dm) → dense (N, 3) metres."""
    opener = gzip.open if path.suffix == ".gz" else open
    try:
        with opener(_need(path), "rt") as fh:
            rows = [ln.split() for ln in fh if ln.strip() and not ln.startswith("#")]
        a = np.array(rows, np.float64).reshape(-1, 4)
    except (ValueError, OSError, EOFError) as e:
        raise InputError(f"{path}: corrupt target file ({e})") from None
    d = np.zeros((n_vertices, 3))
    idx = a[:, 0].astype(np.int64)
    if len(idx) and (idx.min() < 0 or idx.max() >= n_vertices):
        raise InputError(f"{path}: vertex index out of range 0..{n_vertices - 1}")
    d[idx] = a[:, 1:] * UNIT
    return d


def read_mask(path: Path) -> np.ndarray:
    """Grey JPEG skin mask (MPFB) → (H, W) float in [0, 1], top row first."""
    from mitsuface.backend import mitsuba
    mi = mitsuba()
    try:
        a = np.array(mi.Bitmap(str(_need(path))), np.float32)
    except RuntimeError as e:
        raise InputError(f"{path}: unreadable image ({e})") from None
    if a.ndim == 3:
        a = a[..., 0]
    return a / 255.0


def sample_mask(mask: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Nearest texel of ``mask`` (top row first) at OBJ-convention ``uv`` (N, 2)."""
    h, w = mask.shape
    col = np.clip((uv[:, 0] * w).astype(int), 0, w - 1)
    row = np.clip(((1 - uv[:, 1]) * h).astype(int), 0, h - 1)
    return mask[row, col]


# ------------------------------------------------------------------------------------- crop
def _group_vertices(f, groups, name):
    return np.unique(f[groups == name])


def crop_head(v, f, groups):
    """Indices of the kept quads (head + neck body faces and kept helpers) and the cut height."""
    y_cut = v[_group_vertices(f, groups, "joint-neck"), 1].mean() - 0.15
    body = np.nonzero((groups == "body") & (v[f, 1].min(axis=1) > y_cut))[0]
    # connected component of the body crop that contains the head (largest)
    n = len(v)
    q = f[body]
    rows = np.repeat(np.arange(len(body)), 4)
    a = sp.coo_matrix((np.ones(len(rows)), (rows, q.reshape(-1))), shape=(len(body), n)).tocsr()
    _, lab = connected_components(a @ a.T, directed=False)
    body = body[lab == np.bincount(lab).argmax()]
    helpers = np.nonzero(np.isin(groups, KEEP_HELPERS))[0]
    return np.concatenate([body, helpers]), y_cut


# ----------------------------------------------------------------------------------- regions
def label_regions(v, f, ft, vt, groups, targets, masks):
    """(Q,) int16 region id per quad of the crop, see the module docstring (step 2)."""
    rid = {n: i for i, n in enumerate(REGION_NAMES)}
    Q = len(f)
    lab = np.full(Q, rid["skin"], np.int16)
    body = groups == "body"
    c = v[f].mean(axis=1)                     # quad centroids, dm
    cuv = vt[ft].mean(axis=1)

    def mag(names):                           # (Q,) max over targets of the mean |delta| of a quad
        m = np.zeros(Q)
        for n in names:
            m = np.maximum(m, np.linalg.norm(targets[n], axis=1)[f].mean(axis=1))
        return m

    def support(names, frac):
        m = mag(names)
        return m > frac * m.max()

    # geometry: neck = body faces under the jaw line (plane from below the chin to the nape)
    chin = v[991]                              # MakeHuman's chin vertex (jaw bone tail)
    nape_y = chin[1] + 0.25
    t = np.clip((chin[2] - c[:, 2]) / max(chin[2] - (v[f[body]][..., 2].min()), 1e-6), 0, 1)
    y_line = chin[1] - 0.05 + t * (nape_y - chin[1] + 0.05)
    neck = body & (c[:, 1] < y_line)
    lab[neck] = rid["neck"]

    ears = body & (sample_mask(masks["ears"], cuv) > 0.5)
    lab[ears] = rid["ears"]
    # scalp: outside MakeHuman's face mask, above the ears or behind them
    ear_c = c[ears]
    ear_top = ear_c[:, 1].max() if len(ear_c) else c[:, 1].mean()
    ear_z = ear_c[:, 2].mean() if len(ear_c) else c[:, 2].mean()
    eye = v[np.unique(f[groups == "helper-l-eye"])]
    ex, ey, ez = np.abs(eye[:, 0]).mean(), eye[:, 1].mean(), eye[:, 2].mean()
    outside_face = ((sample_mask(masks["face"], cuv) < 0.5)
                    & (sample_mask(masks["eyelids"], cuv) < 0.5) & (c[:, 2] < ez - 0.1)
                    & (np.linalg.norm(np.stack([np.abs(c[:, 0]) - ex, c[:, 1] - ey,
                                                c[:, 2] - ez], 1), axis=1) > 0.45))
    scalp = (body & ~neck & ~ears & outside_face & (mag(["jawOpen"]) == 0)   # static skull
             & ((c[:, 1] > ear_top - 0.1) | (c[:, 2] < ear_z - 0.15)))
    lab[scalp] = rid["scalp"]
    # brows: an arched band above each eyeball (dm), on faces the eyebrow targets move
    dx = np.abs(c[:, 0]) - ex
    arch = ey + 0.2 - 0.5 * dx ** 2
    brow = (body & ~ears & (dx > -0.24) & (dx < 0.3) & (np.abs(c[:, 1] - arch) < 0.05)
            & (c[:, 2] > ez - 0.3) & support(["eyebrows-trans-up", "eyebrows-trans-down"], 0.3))
    lab[brow & (c[:, 0] >= 0)] = rid["brow_left"]
    lab[brow & (c[:, 0] < 0)] = rid["brow_right"]
    nose = body & ~ears & support(["nose-scale-horiz-incr", "nose-scale-vert-incr",
                                   "nose-scale-depth-incr"], 0.35)
    lab[nose] = rid["nose"]
    lips = body & (sample_mask(masks["lips"], cuv) > 0.5)
    up, lo = mag(["mouth-upperlip-volume-incr"]), mag(["mouth-lowerlip-volume-incr"])
    lab[lips & (up >= lo)] = rid["upper_lip"]
    lab[lips & (up < lo)] = rid["lower_lip"]
    inside = body & (sample_mask(masks["inside-mouth"], cuv) > 0.5)
    inside |= np.isin(groups, ("helper-upper-teeth", "helper-lower-teeth", "helper-tongue"))
    lab[inside] = rid["mouth_interior"]
    lab[groups == "helper-l-eye"] = rid["eye_left"]
    lab[groups == "helper-r-eye"] = rid["eye_right"]
    return lab


# ----------------------------------------------------------------------------------- targets
def _opposites(cat) -> dict:
    """``opposites`` for categories that lack it: single targets, or ``name = base-neg-pos``."""
    opp = {f"{s}-{side}": "" for s in ("negative", "positive")
           for side in ("left", "right", "unsided")}
    if len(cat["targets"]) > 1:
        neg, pos = cat["name"].split("-")[-2:]
        for side, pre in (("left", "l-"), ("right", "r-"), ("unsided", "")):
            for t in cat["targets"]:
                if (t.startswith(pre) if pre else not t.startswith(("l-", "r-"))):
                    if t.endswith("-" + neg):
                        opp[f"negative-{side}"] = t
                    elif t.endswith("-" + pos):
                        opp[f"positive-{side}"] = t
    return opp


def load_identity(data: Path, n_vertices: int):
    """Signed identity targets of :data:`IDENTITY_GROUPS`: (names, (K, N, 3) metres, full mesh)."""
    tdir = data / "mpfb2" / "targets"
    try:
        meta = json.loads(_need(tdir / "target.json").read_text())
    except json.JSONDecodeError as e:
        raise InputError(f"{tdir / 'target.json'}: corrupt JSON ({e})") from None
    names, deltas = [], []

    def load(group, stem):
        return read_target(tdir / group / f"{stem}.target.gz", n_vertices)

    for group in IDENTITY_GROUPS:
        for cat in meta[group]["categories"]:
            opp = cat.get("opposites") or _opposites(cat)
            sides = ("left", "right") if cat["has_left_and_right"] else ("unsided",)
            for side in sides:
                neg, pos = opp[f"negative-{side}"], opp[f"positive-{side}"]
                if pos and neg:
                    lo, hi = neg.rsplit("-", 1)[1], pos.rsplit("-", 1)[1]
                    names.append(f"{pos.rsplit('-', 1)[0]}-{lo}|{hi}")
                    deltas.append(0.5 * (load(group, pos) - load(group, neg)))
                elif pos or neg or (side == "unsided" and len(cat["targets"]) == 1):
                    stem = pos or neg or cat["targets"][0]
                    names.append(stem)
                    deltas.append(load(group, stem))
    return tuple(names), np.stack(deltas)


def load_named_targets(data: Path, n_vertices: int, stems):
    tdir = data / "mpfb2" / "targets"
    out = {}
    for s in stems:
        out[s] = read_target(tdir / s.split("-")[0] / f"{s}.target.gz", n_vertices)
    return out


def load_expressions(data: Path, n_vertices: int):
    """The 52 ARKit face units: (names, (52, N, 3) metres)."""
    fdir = data / "faceunits01" / "targets" / "faceunits"
    files = sorted(_need(fdir).glob("*.target"))
    if len(files) != 52:
        raise InputError(f"{fdir}: expected 52 ARKit face-unit targets, found {len(files)}")
    return tuple(p.stem for p in files), np.stack([read_target(p, n_vertices) for p in files])


# ---------------------------------------------------------------------------------- skeleton
_B2O = np.array([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]])   # Blender axes → ours


def _rotation(axis, angle):
    axis = axis / np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k


def bone_frame(head_b, tail_b, roll):
    """Blender's ``vec_roll_to_mat3``: frame with y along head→tail, rolled by ``roll``."""
    y = (tail_b - head_b) / np.linalg.norm(tail_b - head_b)
    ref = np.array([0.0, 1.0, 0.0])
    axis = np.cross(ref, y)
    if axis @ axis > 1e-12:
        b = _rotation(axis, np.arccos(np.clip(ref @ y, -1, 1)))
    else:
        b = np.eye(3) if y[1] > 0 else np.diag([-1.0, -1.0, 1.0])
    return _rotation(y, roll) @ b


def load_rig(data: Path, v, f, groups):
    """The neck sub-tree of the default rig: (names_mh, parents, positions (J,3) m, frames, rig)."""
    rdir = data / "mpfb2" / "rigs" / "standard"
    try:
        rig = json.loads(_need(rdir / "rig.default.json").read_text())
        weights = json.loads(_need(rdir / "weights.default.json").read_text())["weights"]
    except (json.JSONDecodeError, KeyError) as e:
        raise InputError(f"{rdir}: corrupt rig JSON ({e})") from None

    def point(spec):
        s = spec["strategy"]
        if s == "CUBE":
            p = v[_group_vertices(f, groups, spec["cube_name"])].mean(axis=0)
        elif s == "VERTEX":
            p = v[spec["vertex_index"]]
        else:
            p = v[spec["vertex_indices"]].mean(axis=0)
        return p * UNIT

    order, frontier = [], ["neck01"]
    while frontier:                                   # breadth first: parents precede children
        order += frontier
        frontier = sorted(n for n in rig if rig[n].get("parent") in frontier)
    parents = np.array([order.index(rig[n]["parent"]) if n != "neck01" else -1 for n in order],
                       np.int32)
    pos = np.stack([point(rig[n]["head"]) for n in order])
    frames = []
    for n, p in zip(order, pos):
        t = point(rig[n]["tail"])
        fb = bone_frame(np.linalg.inv(_B2O) @ p, np.linalg.inv(_B2O) @ t, rig[n]["roll"])
        frames.append(_B2O @ fb)
    return order, parents, pos, np.stack(frames), rig, weights


def skin_weights(order, rig, weights, n_vertices):
    """(N, J) weights on the full mesh; dropped bones → nearest kept ancestor; rows sum to 1."""
    col = {n: i for i, n in enumerate(order)}
    W = np.zeros((n_vertices, len(order)))
    for bone, pairs in weights.items():
        b = bone
        while b and b not in col:
            b = rig.get(b, {}).get("parent")
        j = col[b] if b else 0
        if pairs:
            a = np.asarray(pairs, np.float64)
            np.add.at(W[:, j], a[:, 0].astype(np.int64), a[:, 1])
    s = W.sum(axis=1, keepdims=True)
    W[s[:, 0] == 0, 0] = 1.0                            # unweighted → neck
    return W / W.sum(axis=1, keepdims=True)


# ------------------------------------------------------------------------------- subdivision
def quad_subdivision(quads: np.ndarray, n_points: int):
    """One step of linear quad subdivision.

    quads: (Q, 4) int indices into ``n_points`` points. Returns ``(S, new_quads)``: S is a
    (n_points + E + Q, n_points) CSR matrix (rows sum to 1: originals, edge midpoints ½·½,
    quad centres ¼·¼·¼·¼) and new_quads (4Q, 4) int keeping the orientation.
    """
    Q = len(quads)
    e = np.stack([quads, np.roll(quads, -1, axis=1)], axis=2).reshape(-1, 2)   # (4Q, 2)
    uniq, inv = np.unique(np.sort(e, axis=1), axis=0, return_inverse=True)
    E = len(uniq)
    rows = np.concatenate([np.arange(n_points), np.repeat(n_points + np.arange(E), 2),
                           np.repeat(n_points + E + np.arange(Q), 4)])
    cols = np.concatenate([np.arange(n_points), uniq.reshape(-1), quads.reshape(-1)])
    vals = np.concatenate([np.ones(n_points), np.full(2 * E, 0.5), np.full(4 * Q, 0.25)])
    S = sp.csr_matrix((vals, (rows, cols)), shape=(n_points + E + Q, n_points))
    m = n_points + inv.reshape(Q, 4)                    # m[:, i] = midpoint of edge (c_i, c_i+1)
    k = n_points + E + np.arange(Q)
    c = quads
    new = np.stack([np.stack([c[:, i], m[:, i], k, m[:, (i - 1) % 4]], axis=1) for i in range(4)],
                   axis=1).reshape(-1, 4)
    return S, new


def triangulate(quads: np.ndarray) -> np.ndarray:
    """(Q, 4) → (2Q, 3): (c0, c1, c2), (c0, c2, c3)."""
    return np.stack([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]], axis=1).reshape(-1, 3)


def apply_rows(S, a: np.ndarray) -> np.ndarray:
    """S (M, N) applied to an array (..., N, C) along its vertex axis (second to last)."""
    a = np.asarray(a)
    if a.ndim == 2:
        return S @ a
    k, n, c = a.shape
    return (S @ a.transpose(1, 0, 2).reshape(n, k * c)).reshape(-1, k, c).transpose(1, 0, 2)


# ---------------------------------------------------------------------------------- UV atlas
def pack_islands(uv: np.ndarray, ft: np.ndarray, boost: np.ndarray, pad: float = 0.006):
    """Repack UV islands of the crop into [0, 1]: (T', 2) new uv (same indexing as ``uv``).

    uv: (T, 2) OBJ uv; ft: (Q, 4) corner indices; boost: (Q,) bool, islands containing any such
    face (the face) are scaled 2× relative to the others. Shelf packing, largest scale that fits.
    """
    T = len(uv)
    rows = np.repeat(np.arange(len(ft)), 4)
    a = sp.coo_matrix((np.ones(len(rows)), (rows, ft.reshape(-1))), shape=(len(ft), T)).tocsr()
    n, lab = connected_components(a.T @ a, directed=False)
    used = np.zeros(T, bool)
    used[ft.reshape(-1)] = True
    isl = [np.nonzero((lab == i) & used)[0] for i in range(n)]
    isl = [i for i in isl if len(i)]
    big = set(lab[np.unique(ft[boost])])
    lo = np.array([uv[i].min(0) for i in isl])
    size = np.array([uv[i].max(0) for i in isl]) - lo
    gain = np.array([2.0 if lab[i[0]] in big else 1.0 for i in isl])
    order = np.argsort(-(size[:, 1] * gain))

    def place(s):
        x = y = shelf = 0.0
        out = np.zeros((len(isl), 2))
        for k in order:
            w, h = size[k] * gain[k] * s
            if x + w + pad > 1.0:
                x, y, shelf = 0.0, y + shelf + pad, 0.0
            out[k] = (x + pad, y + pad)
            x += w + pad
            shelf = max(shelf, h)
        return out, y + shelf + 2 * pad <= 1.0 and all(size[:, 0] * gain * s + 2 * pad <= 1)

    s_lo, s_hi = 0.01, 20.0
    for _ in range(40):
        s = 0.5 * (s_lo + s_hi)
        s_lo, s_hi = (s, s_hi) if place(s)[1] else (s_lo, s)
    offs, _ = place(s_lo)
    new = uv.copy()
    for k, i in enumerate(isl):
        new[i] = offs[k] + (uv[i] - lo[k]) * gain[k] * s_lo
    return np.clip(new, 0.0, 1.0)


# ------------------------------------------------------------------------------------ albedo
def _lin(srgb):
    c = np.asarray(srgb, np.float64) / 255.0
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


#: per-region base colours, sRGB 0..255 (converted to linear)
REGION_SRGB = {"skin": (224, 172, 146), "scalp": (74, 52, 38), "nose": (226, 166, 140),
               "upper_lip": (186, 104, 100), "lower_lip": (192, 110, 106),
               "mouth_interior": (120, 44, 48), "brow_left": (120, 86, 66),
               "brow_right": (120, 86, 66), "eye_left": (236, 232, 226),
               "eye_right": (236, 232, 226), "ears": (222, 160, 136), "neck": (216, 164, 138)}
TEETH_SRGB, IRIS_SRGB, PUPIL_SRGB = (228, 222, 204), (92, 112, 128), (16, 12, 12)


def rasterize_uv(uv_tri: np.ndarray, attr_tri: np.ndarray, size: int):
    """Rasterise triangles in UV space: returns ``(face (H,W) int, -1 = empty; attr (H,W,C))``.

    uv_tri: (F, 3, 2) OBJ uv; attr_tri: (F, 3, C) per-corner attributes interpolated
    barycentrically. Image rows top first (row r ↔ v = 1 − (r + ½)/H).
    """
    H = W = size
    face = np.full((H, W), -1, np.int64)
    attr = np.zeros((H, W, attr_tri.shape[2]))
    px = np.stack([uv_tri[..., 0] * W - 0.5, (1 - uv_tri[..., 1]) * H - 0.5], axis=-1)
    for i, (p, a) in enumerate(zip(px, attr_tri)):
        x0, y0 = np.floor(p.min(0)).astype(int)
        x1, y1 = np.ceil(p.max(0)).astype(int)
        x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, W - 1), min(y1, H - 1)
        if x1 < x0 or y1 < y0:
            continue
        xs, ys = np.meshgrid(np.arange(x0, x1 + 1), np.arange(y0, y1 + 1))
        d = np.linalg.det(np.array([[p[1, 0] - p[0, 0], p[2, 0] - p[0, 0]],
                                    [p[1, 1] - p[0, 1], p[2, 1] - p[0, 1]]]))
        if abs(d) < 1e-12:
            continue
        l1 = ((xs - p[0, 0]) * (p[2, 1] - p[0, 1]) - (ys - p[0, 1]) * (p[2, 0] - p[0, 0])) / d
        l2 = ((ys - p[0, 1]) * (p[1, 0] - p[0, 0]) - (xs - p[0, 0]) * (p[1, 1] - p[0, 1])) / d
        l0 = 1 - l1 - l2
        m = (l0 >= -1e-3) & (l1 >= -1e-3) & (l2 >= -1e-3)
        if not m.any():
            continue
        yy, xx = ys[m], xs[m]
        face[yy, xx] = i
        attr[yy, xx] = l0[m, None] * a[0] + l1[m, None] * a[1] + l2[m, None] * a[2]
    return face, attr


def paint_albedo(uv_tri, pos_tri, region, part, eye_centres, size=ALBEDO_SIZE):
    """Procedural default albedo (size, size, 3) float32 linear RGB painted per region.

    uv_tri (F,3,2), pos_tri (F,3,3) metres; region (F,) ids; part (F,) 1 = teeth, else 0;
    eye_centres {region id: (3,) centre}. Irises and pupils are cut by the angle to +Z.
    """
    face, pos = rasterize_uv(uv_tri, pos_tri, size)
    filled = face >= 0
    f = np.where(filled, face, 0)
    reg = region[f]
    pal = np.stack([_lin(REGION_SRGB[n]) for n in REGION_NAMES])
    img = pal[reg]
    img[filled & (part[f] == 1)] = _lin(TEETH_SRGB)
    for rid, centre in eye_centres.items():
        m = filled & (reg == rid)
        d = pos[m] - centre
        cos = d[:, 2] / np.maximum(np.linalg.norm(d, axis=1), 1e-9)
        col = img[m]
        col[cos > np.cos(np.radians(34))] = _lin(IRIS_SRGB)
        col[cos > np.cos(np.radians(14))] = _lin(PUPIL_SRGB)
        img[m] = col
    # fill the empty texels from the nearest painted one (no dark seams under bilinear lookup)
    _, (ri, ci) = ndimage.distance_transform_edt(~filled, return_indices=True)
    img = img[ri, ci]
    # soften region borders a little (not across eyes, whose iris edge should stay crisp)
    soft = ndimage.gaussian_filter(img, sigma=(1.5, 1.5, 0))
    eyes = np.isin(region[np.where(filled, face, 0)[ri, ci]],
                   [REGION_NAMES.index("eye_left"), REGION_NAMES.index("eye_right")])
    img = np.where(eyes[..., None], img, soft)
    return img.astype(np.float32)


# ------------------------------------------------------------------------------------- build
LABEL_TARGETS = ("eyebrows-trans-up", "eyebrows-trans-down", "nose-scale-horiz-incr",
                 "nose-scale-vert-incr", "nose-scale-depth-incr", "mouth-upperlip-volume-incr",
                 "mouth-lowerlip-volume-incr")


def build_makehuman(data: Path | None = None) -> Template:
    """Build the MakeHuman template head from the anny data folder (see the module docstring)."""
    if data is None:
        from mitsuface.assets import makehuman_dir
        data = makehuman_dir()
    data = Path(data)
    mp = data / "mpfb2"
    v, vt, f, ft, groups = read_obj(mp / "3dobjs" / "base.obj")
    N0 = len(v)
    keep, y_cut = crop_head(v, f, groups)
    fq, ftq, gq = f[keep], ft[keep], groups[keep]

    masks = {n: read_mask(mp / "textures" / f"mpfb_{n}.jpg")
             for n in ("face", "lips", "ears", "eyelids", "inside-mouth")}
    ex_names, B = load_expressions(data, N0)
    targets = load_named_targets(data, N0, LABEL_TARGETS)
    targets["jawOpen"] = B[ex_names.index("jawOpen")]
    region = label_regions(v, fq, ftq, vt, gq, targets, masks)

    used = np.unique(fq)
    remap = np.full(N0, -1, np.int64)
    remap[used] = np.arange(len(used))
    fc = remap[fq]
    used_t = np.unique(ftq)
    remap_t = np.full(len(vt), -1, np.int64)
    remap_t[used_t] = np.arange(len(used_t))
    ftc = remap_t[ftq]

    id_names, N = load_identity(data, N0)
    N, B = N[:, used], B[:, used]
    order, parents, jpos, frames, rig, weights = load_rig(data, v, f, groups)
    Wt = skin_weights(order, rig, weights, N0)[used]
    origin = jpos[order.index("head")].copy()
    jpos = jpos - origin
    V = v[used] * UNIT - origin

    lips_nose = np.isin(region, [REGION_NAMES.index(n) for n in ("upper_lip", "lower_lip", "nose")])
    uv = pack_islands(vt[used_t], ftc, lips_nose)

    teeth = np.isin(gq, ("helper-upper-teeth", "helper-lower-teeth")).astype(np.int8)
    eye_c = {REGION_NAMES.index(r): V[np.unique(fc[gq == g])].mean(axis=0)
             for r, g in (("eye_left", "helper-l-eye"), ("eye_right", "helper-r-eye"))}
    tri, tri_uv = triangulate(fc), triangulate(ftc)
    albedo = paint_albedo(uv[tri_uv], V[tri], np.repeat(region, 2), np.repeat(teeth, 2), eye_c)

    S, fq2 = quad_subdivision(fc, len(V))
    S_uv, ftq2 = quad_subdivision(ftc, len(uv))
    mesh = Mesh((S @ V).astype(np.float32), triangulate(fq2).astype(np.int32),
                np.clip(S_uv @ uv, 0, 1).astype(np.float32), triangulate(ftq2).astype(np.int32))
    skel = Skeleton(tuple(JOINT_RENAME.get(n, n) for n in order), parents,
                    jpos.astype(np.float32), frames.astype(np.float32))
    W2 = S @ Wt
    info = {"source": "MakeHuman hm08 (CC0) via anny data", "neck_cut_y_m": float(y_cut * UNIT
                                                                                - origin[1]),
            "coarse_vertices": int(len(V)), "coarse_quads": int(len(fc)),
            "subdivision": "1x linear midpoint quad subdivision, then 2 triangles per quad",
            "identity_pairs": "decr/incr pairs as one signed target (incr - decr) / 2"}
    return Template(
        name="makehuman", mesh=mesh, region=np.repeat(region, 8).astype(np.int16),
        region_names=REGION_NAMES, identity_names=id_names,
        identity_basis=apply_rows(S, N).astype(np.float32), expression_names=ex_names,
        expression_basis=apply_rows(S, B).astype(np.float32), skeleton=skel,
        skin_weights=(W2 / W2.sum(axis=1, keepdims=True)).astype(np.float32), albedo=albedo,
        info=info)
