"""Remove the self-intersections that geometry refinement (§4.3) adds to the template mesh.

Refinement moves every vertex of the fixed topology (v⁰ → v^k), but the photos constrain only
the visible skin. The template's internal parts drift with the LargeSteps smoothing: the
eyeballs, the upper and lower teeth and the tongue (detached shells) and the mouth bag (the
``mouth_interior`` faces of the main surface). The template itself has them interpenetrating —
the eyelid margins dip into the eyeballs, the teeth roots pierce the gums — so when a shell and
its partner surface move differently the intersection curve slides onto other triangles and
:mod:`mitsuface.mesh_validity` counts *new* pairs against v⁰ (eyeball–eyelid, teeth–mouth bag,
teeth–tongue on the study runs).

:func:`resolve_intersections` moves these parts as a rig would (the paper's rig transfer moves
the internal parts with the surrounding skin). Each *group* g — one per eyeball, one for the
mouth (both teeth shells, the tongue and the mouth bag) — gets one rigid motion (R_g, t_g), a
least-squares (Kabsch) fit of the displacement v⁰ → v^k of its *anchors*: for an eyeball the
eyelid (skin) vertices of the faces that intersect it in v⁰; for the mouth (``mouth_anchor``)
its own rigid vertices ("self": the rigid motion closest to where refinement left the teeth,
tongue and deep bag) or the lip seam ("seam"). A vertex i of group g with weight w_i ∈ [0, 1] is
placed at

    v_i = v^k_i + w_i · (R_g v⁰_i + t_g − v^k_i),

with w = 1 on the shells, on the eyelid anchors and on the bag away from the lips (the bag's w
rises from 0 at the lip seam to 1 at ``blend_radius``). Skin around a w = 1 skin vertex follows
with a smoothstep falloff (radius ``skin_blend`` to 3 ``skin_blend``, wider where the rigid
pose is farther from v^k) so the skin does not fold. Parts moved by one rigid motion keep
exactly the intersecting pairs they had in v⁰ (the eyelid anchors are exactly the lid faces
that intersect the eyeball). Then, at most ``max_iters`` rounds of repair: every face of a
remaining new pair (or of a triangle the repair flipped) that is not yet fully rigid joins the
group of its own or its partner's vertices (w = 1, with the falloff); a pair with no group
(skin against skin) or of two rigid faces pulls its skin (with the falloff) a quarter of the
way more towards v⁰ + the pair's mean displacement. Triangles flipped against v⁰ (by the
refinement or by the repair) are repaired the same way, as a pair of the face with itself.
Skin therefore moves only near the eyelid margins and where an intersection or a flip asks.
If problems remain after ``max_iters`` rounds (skin folded through skin, as refinement with
poor inputs produces), their neighbourhoods are blended back to v⁰ (smooth falloff), growing
until none is left (``reverted_vertices`` in the info; at worst the whole mesh is v⁰): the result never has a
new pair or a flip.
Units: metres (``blend_radius``), vertices (V, 3), faces (F, 3).
"""
from __future__ import annotations

import time

import numpy as np

from mitsuface.errors import InputError
from mitsuface.types import Mesh

#: Template regions of the main surface that photos do not constrain (moved with the mouth).
BAG_REGIONS = ("mouth_interior",)
#: Rounds of the last-resort revert (neighbourhoods of 2·skin_blend · 2^r) before the whole mesh
#: goes back to v⁰.
REVERT_ROUNDS = 12
REVERT_GROWTH = 1.5


def _components(faces: np.ndarray, n_vertices: int) -> np.ndarray:
    """(F,) int component label per face (faces sharing a vertex are connected); the largest
    component is 0, the detached shells 1, 2, … (ordered by their smallest face index)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    f = np.asarray(faces, np.int64)
    a = coo_matrix((np.ones(f.size), (np.repeat(np.arange(len(f)), 3), f.ravel())),
                   shape=(len(f), n_vertices)).tocsr()
    _, lab = connected_components(a @ a.T, directed=False)
    big = np.bincount(lab).argmax()
    lab = np.where(lab == big, -1, lab)
    _, lab = np.unique(lab, return_inverse=True)        # -1 → 0, the others 1..
    return lab.astype(np.int64)


def _smoothstep(x):
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3 - 2 * x)


def resolve_intersections(mesh: Mesh, start: Mesh, template, start_pairs: np.ndarray | None = None,
                          blend_radius: float = 0.003, max_iters: int = 30,
                          mouth_anchor: str = "self", skin_blend: float = 0.002,
                          anchor_radius: float = 0.005, repair_flips: bool = True) -> tuple[Mesh, dict]:
    """Return (repaired mesh, info): the refined mesh with its internal parts moved rigidly
    with the surrounding skin (module docstring) until no new self-intersecting pair is left.

    mesh:  refined mesh v^k, (V, 3) vertices in metres, the template's faces (F, 3).
    start: start mesh v⁰ (same faces); pairs are "new" and triangles "flipped" against it.
    template: :class:`~mitsuface.types.Template` whose per-face ``region`` (F,) labels and
        ``region_names`` give the mouth bag (:data:`BAG_REGIONS`).
    start_pairs: optional (P, 2) int self-intersecting pairs of ``start`` (``refine_run``
        saves them as ``start/self_intersecting_pairs.npy``); computed when None.
    blend_radius: metres, the bag's weight rises from 0 at the lip seam to 1 at this distance.
    mouth_anchor: "self" or "seam", the anchors of the mouth's rigid motion (module docstring).
    skin_blend: metres, the skin falloff radius around skin that moves rigidly (0: none).
    anchor_radius: metres, a shell that intersects nothing in v⁰ follows the skin within this
        distance of it.
    repair_flips: also repair the triangles that refinement flipped (n·n⁰ < 0): they join a
        group or are pulled back like a skin-against-skin pair; False: only those the repair
        itself would flip.
    max_iters: bound on the repair rounds (each runs one intersection test, ~0.2–0.5 s on the
        38k-face MakeHuman head).
    A mesh without new pairs (and, with ``repair_flips``, without flips) is returned unchanged
    (the same object). info (JSON-ready):
    new_pairs_before/after, flipped_before/after (vs ``start``), iterations, reverted_vertices and
    revert_rounds (the last resort), moved_vertices,
    moved_skin_vertices, max_move_skin_mm, max_move_internal_mm, seconds, groups (per group:
    anchors, rotation_deg, translation_mm, anchor_rms_mm = rigid-fit residual of the anchors).
    """
    from scipy.spatial import cKDTree
    from mitsuface.evaluate import align_rigid_landmarks
    from mitsuface.mesh_validity import flipped_triangles, new_pairs, self_intersecting_pairs
    t0 = time.perf_counter()
    for name, m in (("mesh", mesh), ("start", start)):
        if not isinstance(m, Mesh):
            raise InputError(f"resolve_intersections(): {name} must be a Mesh, got "
                             f"{type(m).__name__}")
    f = np.asarray(mesh.faces, np.int64)
    if start.faces.shape != mesh.faces.shape or not np.array_equal(start.faces, mesh.faces):
        raise InputError(f"resolve_intersections(): mesh and start must share the faces, got "
                         f"{mesh.faces.shape} and {start.faces.shape}")
    region = np.asarray(template.region)
    if region.shape != (len(f),):
        raise InputError(f"resolve_intersections(): template region labels {region.shape} do "
                         f"not match the mesh's {len(f)} faces")
    if not (np.isfinite(mesh.vertices).all() and np.isfinite(start.vertices).all()):
        raise InputError("resolve_intersections(): non-finite vertices")
    if mouth_anchor not in ("self", "seam"):
        raise InputError(f"resolve_intersections(): mouth_anchor must be 'self' or 'seam', got "
                         f"{mouth_anchor!r}")
    if skin_blend < 0:
        raise InputError(f"resolve_intersections(): skin_blend must be ≥ 0, got {skin_blend}")
    if max_iters < 0 or not blend_radius > 0:
        raise InputError(f"resolve_intersections(): need max_iters ≥ 0 and blend_radius > 0, "
                         f"got {max_iters}, {blend_radius}")
    V = mesh.n_vertices
    v0 = np.asarray(start.vertices, np.float64)
    vk = np.asarray(mesh.vertices, np.float64)
    p0 = self_intersecting_pairs(start) if start_pairs is None else \
        np.asarray(start_pairs, np.int64).reshape(-1, 2)
    old = np.sort(p0, axis=1)

    new = new_pairs(self_intersecting_pairs(mesh), old)
    info = {"new_pairs_before": int(len(new)),
            "flipped_before": int(len(flipped_triangles(mesh, start))), "groups": {}}
    if len(new) == 0 and not (repair_flips and info["flipped_before"]):
        info.update(new_pairs_after=0, flipped_after=info["flipped_before"], iterations=0,
                    reverted_vertices=0, revert_rounds=0, moved_vertices=0, moved_skin_vertices=0, max_move_skin_mm=0.0,
                    max_move_internal_mm=0.0, seconds=round(time.perf_counter() - t0, 3))
        return mesh, info

    # ---- parts: detached shells, the mouth bag, skin (everything else on the main surface)
    comp_f = _components(f, V)
    names = tuple(template.region_names)
    bag_f = (comp_f == 0) & np.isin(region, [names.index(n) for n in BAG_REGIONS if n in names])
    skin_v = np.zeros(V, bool)
    skin_v[f[(comp_f == 0) & ~bag_f].ravel()] = True
    bag_v = np.zeros(V, bool)
    bag_v[f[bag_f].ravel()] = True
    bag_v &= ~skin_v
    seam_v = np.zeros(V, bool)
    seam_v[f[bag_f].ravel()] = True
    seam_v &= skin_v                                     # where the bag meets the lips
    shell_v = [np.unique(f[comp_f == c]) for c in range(1, int(comp_f.max()) + 1)]
    # a shell in start pairs with the bag belongs to the mouth group; the others (eyeballs) are
    # groups of their own, anchored on the skin they intersect in v⁰
    group = np.full(V, -1)
    weight = np.zeros(V)
    anchors, gnames = [], []
    mouth = None
    skin_groups = []
    for c, idx in enumerate(shell_v, start=1):
        partners = [b if comp_f[a] == c else a for a, b in p0.tolist()
                    if (comp_f[a] == c) != (comp_f[b] == c)]
        partners = np.asarray(partners, np.int64)
        if not len(partners):                         # touches nothing: follow the skin near it
            group[idx] = len(anchors)
            near = cKDTree(v0[idx]).query(v0[skin_v], distance_upper_bound=anchor_radius)[0]
            anchors.append(np.nonzero(skin_v)[0][np.isfinite(near)])
            gnames.append(f"shell{c}")
        elif bag_f[partners].any():
            if mouth is None:
                mouth = len(anchors)
                anchors.append(np.nonzero(seam_v)[0])
                gnames.append("mouth")
            group[idx] = mouth
        else:
            g = len(anchors)
            a = np.unique(f[partners[comp_f[partners] == 0]])
            a = a[skin_v[a]]
            anchors.append(a)
            gnames.append(f"shell{c}")
            group[idx] = g
            group[a] = g
            weight[a] = 1.0
            skin_groups.append(g)
        weight[idx] = 1.0
    if mouth is not None and bag_v.any() and seam_v.any():
        d = cKDTree(v0[seam_v]).query(v0[bag_v])[0]
        group[bag_v] = mouth
        weight[bag_v] = _smoothstep(d / blend_radius)
    if mouth is not None and mouth_anchor == "self":
        anchors[mouth] = np.nonzero((group == mouth) & (weight >= 1))[0]
    motions = []
    for g, a in enumerate(anchors):
        try:                                            # Umeyama: vk[a] ≈ v0[a] @ R.T + tr
            R, tr = align_rigid_landmarks(v0[a], vk[a])
        except InputError:                              # < 3 or collinear anchors: keep the
            idx = group == g                            # mean shell motion
            R, tr = np.eye(3), (vk[idx] - v0[idx]).mean(0)
        motions.append((R, tr))
        res = v0[a] @ R.T + tr - vk[a] if len(a) else np.zeros((0, 3))
        ang = float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))))
        cen = v0[group == g].mean(0)
        info["groups"][gnames[g]] = {
            "anchors": int(len(a)), "rotation_deg": round(ang, 4),
            "translation_mm": round(float(np.linalg.norm(cen @ R.T + tr - cen)) * 1e3, 4),
            "anchor_rms_mm": round(float(np.sqrt((res ** 2).sum(1).mean())) * 1e3, 4) if len(a)
            else None}
    rigid = np.zeros((V, 3))
    skin_tree = cKDTree(v0[skin_v])
    skin_ids = np.nonzero(skin_v)[0]

    def grow(vx, g):
        """Vertices vx (free or of group g) move rigidly with group g (w = 1); free skin within
        r_i = 4 |R_g v⁰_i + t_g − v^k_i| (clipped to [1, 3] · skin_blend) of vertex i follows with
        w = smoothstep(1 − d / r_i), so w has no step (the skin strain stays ≲ 1/4 for jumps
        up to 1.5 skin_blend)."""
        vx = vx[(group[vx] < 0) | (group[vx] == g)]
        group[vx] = g
        weight[vx] = 1.0
        if len(vx) and back is not None:
            back[vx] = 0.0                               # rigid now: no pull-back on top
        R, tr = motions[g]
        if skin_blend > 0 and len(vx):
            jump = np.linalg.norm(v0[vx] @ R.T + tr - vk[vx], axis=1)
            rad = np.clip(4.0 * jump, skin_blend, 3.0 * skin_blend)
            lists = skin_tree.query_ball_point(v0[vx], rad)
            nb = np.concatenate([np.asarray(l, np.int64) for l in lists])
            src = np.repeat(np.arange(len(vx)), [len(l) for l in lists])
            nb = skin_ids[nb]
            dn = np.linalg.norm(v0[nb] - v0[vx[src]], axis=1)
            w = _smoothstep(1.0 - dn / rad[src])
            keep = (group[nb] < 0) | (group[nb] == g)
            nb, w = nb[keep], w[keep]
            order = np.argsort(-w)                       # largest weight per vertex wins
            nb, w = nb[order], w[order]
            nb, first = np.unique(nb, return_index=True)
            group[nb] = g
            weight[nb] = np.maximum(weight[nb], w[first])
            vx = np.union1d(vx, nb)
        rigid[vx] = v0[vx] @ R.T + tr

    for g, (R, tr) in enumerate(motions):
        idx = group == g
        rigid[idx] = v0[idx] @ R.T + tr
    back = None
    for g in skin_groups:
        grow(anchors[g], g)
    back = np.zeros(V)                                   # skin pulled back towards v⁰ (fallback)
    back_target = vk.copy()

    def place():
        v = vk + weight[:, None] * (rigid - vk)
        return v + back[:, None] * (back_target - v)

    flip_k = set() if repair_flips else set(flipped_triangles(mesh, start).tolist())

    def problems(m):
        """New pairs (P, 2) and flipped faces as (x, x) pairs (without ``repair_flips``: only
        the faces that the repair flipped)."""
        fl = [x for x in flipped_triangles(m, start).tolist() if x not in flip_k]
        return np.concatenate([new_pairs(self_intersecting_pairs(m), old), np.asarray(fl, np.int64).reshape(-1, 1)
                               .repeat(2, 1)])

    def join(x, y) -> bool:
        """Face x joins a group (its own vertices' or face y's); False if it cannot."""
        vx = f[x]
        if (weight[vx] >= 1).all() and (group[vx] >= 0).all():
            return False
        g = group[vx][group[vx] >= 0]
        if not len(g):
            g = group[f[y]][group[f[y]] >= 0]
        if not len(g):
            return False
        grow(vx, int(g[0]))
        return True

    def pull(vx):
        """Skin vertices vx go a quarter of the way (more each round) back to v⁰ + their mean
        displacement; free skin within skin_blend follows with a smoothstep falloff."""
        vx = vx[skin_v[vx]]
        if not len(vx):
            return
        shift = (vk[vx] - v0[vx]).mean(0)
        nb, w = vx, np.ones(len(vx))
        if skin_blend > 0:
            d, j = skin_tree.query(v0[vx], k=64, distance_upper_bound=skin_blend)
            ok = np.isfinite(d)
            nb = np.concatenate([vx, skin_ids[j[ok]]])
            w = np.concatenate([w, _smoothstep(1.0 - d[ok] / skin_blend)])
            order = np.argsort(-w)
            nb, w = nb[order], w[order]
            nb, first = np.unique(nb, return_index=True)
            w = w[first]
        keep = group[nb] < 0                             # rigid vertices stay rigid
        nb, w = nb[keep], w[keep]
        back_target[nb] = v0[nb] + shift
        back[nb] = np.minimum(back[nb] + 0.25 * w, 1.0)

    cur = mesh.with_vertices(place())
    bad = problems(cur)
    it = 0
    while len(bad) and it < max_iters:
        it += 1
        fixed_v = (weight >= 1) & (group >= 0)           # rigid before this round
        for a, b in bad.tolist():
            stuck = fixed_v[f[a]].all() and fixed_v[f[b]].all()
            grouped = (group[f[a]] >= 0).any() or (group[f[b]] >= 0).any()
            if stuck or not grouped:                     # skin against skin (or stuck): pull
                pull(np.unique(f[[a, b]]))               # its skin back towards v⁰ + mean shift
            else:
                join(a, b)
                join(b, a)
        cur = mesh.with_vertices(place())
        bad = problems(cur)
    # last resort (the repair rounds did not converge, e.g. skin folded through skin): the
    # neighbourhood of every remaining problem face goes back to v⁰ — v⁰ itself has no new pair
    # and no flip — fully within r of a problem vertex, with a smoothstep falloff out to 2r, r
    # growing ×REVERT_GROWTH per round from skin_blend; one weight per shell (its
    # largest). After REVERT_ROUNDS rounds the whole mesh is v⁰: this always ends clean.
    reverted = np.zeros(V, bool)
    rounds = 0
    if len(bad):
        shell_of = np.full(V, -1)
        for c, idx in enumerate(shell_v):
            shell_of[idx] = c
        vcur = np.asarray(cur.vertices, np.float64).copy()
        rad = max(skin_blend, 0.001)
        while len(bad):
            rounds += 1
            w = np.zeros(V)
            if rounds > REVERT_ROUNDS:
                w[:] = 1.0
            else:
                vx = np.unique(f[bad.ravel()])
                d = cKDTree(v0[vx]).query(v0, distance_upper_bound=2.0 * rad)[0]
                w = np.where(np.isfinite(d), _smoothstep(2.0 - d / rad), 0.0)   # 1 within rad
                w[vx] = 1.0
                for c in np.unique(shell_of[w > 0][shell_of[w > 0] >= 0]):
                    w[shell_v[c]] = w[shell_v[c]].max()
                rad *= REVERT_GROWTH
            vcur += w[:, None] * (v0 - vcur)
            reverted |= w > 0
            cur = mesh.with_vertices(vcur)
            bad = problems(cur)
    new = new_pairs(self_intersecting_pairs(cur), old)
    d = np.linalg.norm(np.asarray(cur.vertices, np.float64) - vk, axis=1)
    info.update(reverted_vertices=int(reverted.sum()), revert_rounds=rounds)
    info.update(new_pairs_after=int(len(new)),
                flipped_after=int(len(flipped_triangles(cur, start))), iterations=it,
                moved_vertices=int((d > 0).sum()), moved_skin_vertices=int((d[skin_v] > 0).sum()),
                max_move_skin_mm=round(float(d[skin_v].max(initial=0)) * 1e3, 4),
                max_move_internal_mm=round(float(d[~skin_v].max(initial=0)) * 1e3, 4),
                seconds=round(time.perf_counter() - t0, 3))
    return cur, info
