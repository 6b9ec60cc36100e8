"""Mesh validity after refinement (§4.4): flipped triangles and self-intersecting triangle pairs.

The refinement moves vertices of a fixed topology, so a triangle is *flipped* when its normal
turned by more than 90° against the same triangle of the start mesh v⁰ (n·n⁰ < 0). Triangle
pairs that intersect are found in two steps: pymeshlab's per-face self-intersection selection
(MeshLab's ``compute_selection_by_self_intersections_per_face``) narrows the faces down, then
every pair of selected faces that does not share a vertex and whose bounding boxes overlap is
tested exactly (an edge of one triangle crosses the other, Möller–Trumbore on segments). Coplanar
overlaps are not counted. The template itself has intersecting parts (eyeballs in the lids,
teeth), so what matters is the pairs *new* against the start mesh (:func:`validity_report`).

A *part* is a connected component of the mesh (faces joined through shared vertices): the
MakeHuman template has six — skin, tongue, two eyeballs, two rows of teeth. A pair of crossing
triangles is a *self*-intersection of a surface when both lie in the same part; a pair from two
parts is where one separate object pokes into another (the template at rest has 894 such pairs,
skin against eyeballs and teeth, and none within a part). :func:`validity_report` counts both.
"""
from __future__ import annotations

import numpy as np

from mitsuface.types import Mesh


def face_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(F, 3) float64 unit normals (right-hand rule, counter-clockwise = outside); zero-area → 0."""
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    ln = np.linalg.norm(n, axis=1, keepdims=True)
    return np.where(ln > 0, n / np.maximum(ln, 1e-300), 0.0)


def flipped_triangles(mesh: Mesh, reference: Mesh) -> np.ndarray:
    """Indices (K,) int64 of the faces whose normal points against the same face of ``reference``
    (n·n⁰ < 0) or that collapsed to zero area; both meshes must share the faces (F, 3)."""
    if mesh.faces.shape != reference.faces.shape or not np.array_equal(mesh.faces, reference.faces):
        raise ValueError(f"flipped_triangles(): meshes must share the faces, got {mesh.faces.shape} "
                         f"and {reference.faces.shape}")
    n, n0 = face_normals(mesh.vertices, mesh.faces), face_normals(reference.vertices, reference.faces)
    zero = ~np.any(n != 0, axis=1) & np.any(n0 != 0, axis=1)
    return np.nonzero((np.einsum("ij,ij->i", n, n0) < 0) | zero)[0]


def _selected_faces(mesh: Mesh) -> np.ndarray:
    import pymeshlab
    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(np.asarray(mesh.vertices, np.float64),
                               np.asarray(mesh.faces, np.int32)))
    ms.compute_selection_by_self_intersections_per_face()
    return np.nonzero(ms.current_mesh().face_selection_array())[0]


def _segment_hits_triangle(p, q, a, b, c, eps=1e-12) -> np.ndarray:
    """(N,) bool: segment p→q crosses triangle abc (all (N, 3) float64), endpoints inclusive."""
    d = q - p
    e1, e2 = b - a, c - a
    h = np.cross(d, e2)
    det = np.einsum("ij,ij->i", e1, h)
    ok = np.abs(det) > eps * np.linalg.norm(e1, axis=1) * np.linalg.norm(e2, axis=1) * \
        np.maximum(np.linalg.norm(d, axis=1), 1e-300)
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
    s = p - a
    u = np.einsum("ij,ij->i", s, h) * inv
    qv = np.cross(s, e1)
    w = np.einsum("ij,ij->i", d, qv) * inv
    t = np.einsum("ij,ij->i", e2, qv) * inv
    return ok & (u >= 0) & (w >= 0) & (u + w <= 1) & (t >= 0) & (t <= 1)


def triangles_intersect(v: np.ndarray, fa: np.ndarray, fb: np.ndarray) -> np.ndarray:
    """(N,) bool: faces fa (N, 3) and fb (N, 3) of vertices v (V, 3) cross (non-coplanar test)."""
    A, B = v[fa], v[fb]
    hit = np.zeros(len(fa), bool)
    for X, Y in ((A, B), (B, A)):
        for i, j in ((0, 1), (1, 2), (2, 0)):
            hit |= _segment_hits_triangle(X[:, i], X[:, j], Y[:, 0], Y[:, 1], Y[:, 2])
    return hit


def self_intersecting_pairs(mesh: Mesh) -> np.ndarray:
    """(P, 2) int64 sorted face index pairs (i < j) of triangles that cross each other and share
    no vertex (module docstring for the method)."""
    from scipy.spatial import cKDTree
    sel = _selected_faces(mesh)
    if len(sel) < 2:
        return np.zeros((0, 2), np.int64)
    v = np.asarray(mesh.vertices, np.float64)
    f = np.asarray(mesh.faces, np.int64)[sel]
    tri = v[f]
    lo, hi = tri.min(1), tri.max(1)
    centre = (lo + hi) / 2
    radius = float(np.linalg.norm(hi - lo, axis=1).max())
    pairs = cKDTree(centre).query_pairs(radius, output_type="ndarray")
    if len(pairs) == 0:
        return np.zeros((0, 2), np.int64)
    i, j = pairs[:, 0], pairs[:, 1]
    overlap = np.all((lo[i] <= hi[j]) & (lo[j] <= hi[i]), axis=1)
    share = (f[i][:, :, None] == f[j][:, None, :]).any(axis=(1, 2))
    i, j = i[overlap & ~share], j[overlap & ~share]
    hit = triangles_intersect(v, f[i], f[j])
    out = np.sort(np.stack([sel[i[hit]], sel[j[hit]]], axis=1), axis=1)
    return out[np.lexsort((out[:, 1], out[:, 0]))]


def new_pairs(pairs: np.ndarray, start_pairs: np.ndarray) -> np.ndarray:
    """(P, 2) int64 rows of ``pairs`` (sorted face-index pairs, :func:`self_intersecting_pairs`)
    that are not in ``start_pairs`` (the same for v⁰)."""
    old = {tuple(p) for p in np.asarray(start_pairs, np.int64).reshape(-1, 2).tolist()}
    keep = [p for p in np.asarray(pairs, np.int64).reshape(-1, 2).tolist() if tuple(p) not in old]
    return np.asarray(keep, np.int64).reshape(-1, 2)


def face_parts(faces: np.ndarray, n_vertices: int) -> np.ndarray:
    """(F,) int64 part label per face: the connected component (through shared vertices) it lies
    in, numbered 0.. by scipy's ``connected_components``. faces: (F, 3) int vertex indices."""
    import scipy.sparse as sp
    from scipy.sparse.csgraph import connected_components
    f = np.asarray(faces, np.int64).reshape(-1, 3)
    adj = sp.coo_matrix((np.ones(f.size), (f.ravel(), np.roll(f, 1, axis=1).ravel())),
                        shape=(int(n_vertices), int(n_vertices)))
    return connected_components(adj, directed=False)[1].astype(np.int64)[f[:, 0]]


def within_part(pairs: np.ndarray, parts: np.ndarray) -> np.ndarray:
    """(P,) bool: the face pair (P, 2) lies in one part (``parts``: :func:`face_parts`)."""
    p = np.asarray(pairs, np.int64).reshape(-1, 2)
    return parts[p[:, 0]] == parts[p[:, 1]]


def validity_report(mesh: Mesh, start: Mesh, start_pairs: np.ndarray | None = None) -> dict:
    """Counts for the log: flipped triangles vs ``start`` (v⁰), self-intersecting pairs of
    ``mesh`` and of ``start`` and the pairs that are new (in ``mesh`` but not in ``start``), each
    also split into pairs within one part (a surface crossing itself) and between two parts
    (module docstring)."""
    pairs = self_intersecting_pairs(mesh)
    p0 = self_intersecting_pairs(start) if start_pairs is None else np.asarray(start_pairs)
    new = new_pairs(pairs, p0)
    parts = face_parts(mesh.faces, mesh.n_vertices)
    w, w0, wn = within_part(pairs, parts), within_part(p0, parts), within_part(new, parts)
    return {"flipped_triangles": int(len(flipped_triangles(mesh, start))),
            "self_intersecting_pairs": int(len(pairs)),
            "self_intersecting_pairs_start": int(len(p0)),
            "new_self_intersecting_pairs": int(len(new)),
            "parts": int(parts.max() + 1) if len(parts) else 0,
            "self_intersecting_pairs_within_parts": int(w.sum()),
            "self_intersecting_pairs_within_parts_start": int(w0.sum()),
            "new_self_intersecting_pairs_within_parts": int(wn.sum()),
            "pairs_between_parts": int((~w).sum()),
            "pairs_between_parts_start": int((~w0).sum()),
            "faces": int(mesh.n_faces)}
