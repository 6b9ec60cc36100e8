"""resolve_intersections: an "eyelid" sheet pushed into an "eyeball" sphere is repaired to 0 new
self-intersecting pairs and 0 flips; a mesh with no new pair comes back unchanged."""
from types import SimpleNamespace

import numpy as np
import pytest

from mitsuface.errors import InputError
from mitsuface.mesh_validity import validity_report
from mitsuface.resolve_intersections import resolve_intersections
from mitsuface.types import Mesh

R_EYE = 0.012          # m, eyeball radius
DIP = 0.0004           # m, the lid dips this far into the eyeball in v⁰ (as in the template)


def _scene():
    """Start mesh v⁰: a 60 × 60 mm sheet ("skin", 1 mm grid, normal +z) at z = R_EYE − DIP over a
    detached icosphere ("eye_left", radius R_EYE at the origin). Returns (Mesh, template)."""
    import trimesh
    n = 61
    x, y = np.meshgrid(np.linspace(-0.03, 0.03, n), np.linspace(-0.03, 0.03, n))
    sv = np.stack([x.ravel(), y.ravel(), np.full(n * n, R_EYE - DIP)], 1)
    i = np.arange(n - 1)[:, None] * n + np.arange(n - 1)[None, :]
    i = i.ravel()
    sf = np.concatenate([np.stack([i, i + 1, i + n + 1], 1), np.stack([i, i + n + 1, i + n], 1)])
    ico = trimesh.creation.icosphere(subdivisions=3, radius=R_EYE)
    v = np.concatenate([sv, ico.vertices]).astype(np.float32)
    f = np.concatenate([sf, ico.faces + len(sv)]).astype(np.int32)
    mesh = Mesh(v, f, np.zeros((1, 2), np.float32), np.zeros_like(f))
    region = np.concatenate([np.zeros(len(sf)), np.ones(len(ico.faces))]).astype(np.int16)
    return mesh, SimpleNamespace(region=region, region_names=("skin", "eye_left")), len(sv)


def _pushed(start: Mesh, n_sheet: int) -> Mesh:
    """Refined mesh: the sheet is shifted 1 mm sideways and dented 1.5 mm (Gaussian, σ = 4 mm)
    into the eyeball near the centre; the eyeball stays (as refinement leaves internal parts)."""
    v = start.vertices.astype(np.float64).copy()
    s = v[:n_sheet]
    r2 = s[:, 0] ** 2 + s[:, 1] ** 2
    s[:, 2] -= 0.0015 * np.exp(-0.5 * r2 / 0.004 ** 2)
    s[:, 0] += 0.001
    v[:n_sheet] = s
    return start.with_vertices(v)


def test_lid_pushed_into_eyeball_is_repaired():
    start, t, n_sheet = _scene()
    mesh = _pushed(start, n_sheet)
    before = validity_report(mesh, start)
    assert before["self_intersecting_pairs_start"] > 0      # the lid dips into the eye in v⁰
    assert before["new_self_intersecting_pairs"] > 0
    out, info = resolve_intersections(mesh, start, t)
    after = validity_report(out, start)
    assert after["new_self_intersecting_pairs"] == 0
    assert after["flipped_triangles"] == 0
    assert info["new_pairs_before"] == before["new_self_intersecting_pairs"]
    assert info["new_pairs_after"] == 0 and info["flipped_after"] == 0
    assert out.faces is mesh.faces and out.vertices.shape == mesh.vertices.shape
    # the eyeball moved with the lid; skin away from it (> 12 mm from the axis) is untouched
    d = np.linalg.norm(out.vertices.astype(np.float64) - mesh.vertices, axis=1)
    far = np.hypot(start.vertices[:n_sheet, 0], start.vertices[:n_sheet, 1]) > 0.012
    assert d[:n_sheet][far].max() == 0.0
    assert d[n_sheet:].min() > 0.0005                        # the whole eyeball followed
    # the skin it moved moved by less than the push (1.5 mm)
    assert d[:n_sheet].max() < 0.0015


def test_no_new_intersection_returns_mesh_unchanged():
    start, t, n_sheet = _scene()
    v = start.vertices.copy()
    v[:n_sheet, 2] += 0.002                 # lid lifted off the eyeball: old pairs gone, none new
    mesh = start.with_vertices(v)
    assert validity_report(mesh, start)["new_self_intersecting_pairs"] == 0
    out, info = resolve_intersections(mesh, start, t)
    assert out is mesh
    assert info["new_pairs_before"] == 0 and info["new_pairs_after"] == 0
    assert info["moved_vertices"] == 0


def test_bad_input():
    start, t, n_sheet = _scene()
    other = Mesh(start.vertices, start.faces[:-1], start.uv, start.face_uv[:-1])
    with pytest.raises(InputError):
        resolve_intersections(other, start, t)
    with pytest.raises(InputError):
        resolve_intersections(start, start, SimpleNamespace(region=t.region[:-1],
                                                            region_names=t.region_names))
    with pytest.raises(InputError):
        resolve_intersections(start, start, t, max_iters=-1)


def test_flipped_skin_triangle_is_repaired():
    start, t, n_sheet = _scene()
    v = start.vertices.astype(np.float64).copy()
    v[:n_sheet, 2] += 0.002                  # lid lifted off the eyeball: no pair at all
    # a sheet vertex far from the eye (x = y = 20 mm, 1 mm grid) dragged 3 mm sideways: the
    # triangles around it turn over
    k = int(np.argmin(np.linalg.norm(v[:n_sheet, :2] - [0.02, 0.02], axis=1)))
    v[k, 0] += 0.003
    mesh = start.with_vertices(v)
    before = validity_report(mesh, start)
    assert before["flipped_triangles"] > 0 and before["new_self_intersecting_pairs"] >= 0
    out, info = resolve_intersections(mesh, start, t)
    after = validity_report(out, start)
    assert after["flipped_triangles"] == 0 and after["new_self_intersecting_pairs"] == 0
    assert info["flipped_before"] == before["flipped_triangles"] and info["flipped_after"] == 0
    # only skin near the dragged vertex moved (falloff ≤ 3 · skin_blend = 6 mm); the eyeball
    # follows the lifted lid (rig transfer), the lid's anchors move exactly with it
    d = np.linalg.norm(out.vertices.astype(np.float64) - v, axis=1)[:n_sheet]
    assert d[k] > 0.001
    far = np.linalg.norm(start.vertices[:n_sheet, :2] - start.vertices[k, :2], axis=1) > 0.0065
    assert d[far].max() < 1e-6
    # unchanged when flips are left alone and nothing intersects anew
    same, _ = resolve_intersections(mesh, start, t, repair_flips=False)
    assert same is mesh


def test_last_resort_reverts_only_near_the_problem():
    """With no repair rounds (max_iters = 0) the flipped skin triangle of the dragged vertex is
    left to the last resort: its neighbourhood goes back to v⁰ and the result is valid; skin far
    from it keeps the refined positions."""
    start, t, n_sheet = _scene()
    v = start.vertices.astype(np.float64).copy()
    v[:n_sheet, 2] += 0.002
    k = int(np.argmin(np.linalg.norm(v[:n_sheet, :2] - [0.02, 0.02], axis=1)))
    v[k, 0] += 0.003
    mesh = start.with_vertices(v)
    assert validity_report(mesh, start)["flipped_triangles"] > 0
    out, info = resolve_intersections(mesh, start, t, max_iters=0)
    after = validity_report(out, start)
    assert after["flipped_triangles"] == 0 and after["new_self_intersecting_pairs"] == 0
    assert info["iterations"] == 0 and info["revert_rounds"] >= 1
    assert 0 < info["reverted_vertices"] < n_sheet // 4
    ov = out.vertices.astype(np.float64)
    assert np.allclose(ov[k], start.vertices[k])                     # the dragged vertex: v⁰
    far = np.linalg.norm(start.vertices[:n_sheet, :2] - start.vertices[k, :2], axis=1) > 0.02
    assert np.allclose(ov[:n_sheet][far], v[:n_sheet][far])           # far skin: as refined
