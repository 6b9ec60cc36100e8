"""The MakeHuman template head: contract, regions, bases, rig, LBS, cache and bad input."""
import time

import numpy as np
import pytest

from mitsuface.errors import InputError
from mitsuface.load_makehuman import quad_subdivision, read_target
from mitsuface.skinning import lbs
from mitsuface.template import cache_path, load_template, read_npz, template_info, write_npz
from mitsuface.types import REGION_NAMES, REQUIRED_JOINTS


@pytest.fixture(scope="module")
def T():
    return load_template("makehuman")


def _verts_of(T, region):
    return np.unique(T.mesh.faces[T.region == T.region_id(region)])


def _chin(T):
    """Front-midline vertices 1..4 cm below the lower lip."""
    v = T.mesh.vertices
    lip = v[_verts_of(T, "lower_lip")]
    y0, z0 = lip[:, 1].min(), lip[:, 2].max()
    m = (np.abs(v[:, 0]) < 0.015) & (v[:, 1] < y0 - 0.01) & (v[:, 1] > y0 - 0.04) & (v[:, 2] > z0 - 0.03)
    assert m.sum() >= 5
    return np.nonzero(m)[0]


def test_mesh_contract(T):
    m = T.mesh
    assert m.n_vertices >= 15000
    assert m.vertices.dtype == np.float32 and m.faces.dtype == np.int32
    assert m.uv.min() >= 0 and m.uv.max() <= 1
    assert m.faces.max() < m.n_vertices and m.face_uv.max() < len(m.uv)
    # metres, head-sized, head joint at the origin, face along +Z, +Y up
    ext = m.vertices.max(0) - m.vertices.min(0)
    assert 0.12 < ext[0] < 0.3 and 0.18 < ext[1] < 0.4
    assert np.allclose(T.skeleton.positions[T.skeleton.index("head")], 0, atol=1e-6)
    nose = m.vertices[_verts_of(T, "nose")].mean(0)
    assert nose[2] > 0.05 and abs(nose[0]) < 0.005
    assert m.vertices[_verts_of(T, "scalp")][:, 1].max() > nose[1] + 0.08


def test_faces_point_outward(T):
    v, f = T.mesh.vertices.astype(np.float64), T.mesh.faces
    c = v[f].mean(1)
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    front = np.isin(T.region, [T.region_id(r) for r in ("skin", "nose")]) & (c[:, 2] > 0.08)
    top = (T.region == T.region_id("scalp")) & (c[:, 1] > c[:, 1].max() - 0.03)
    # (nostrils and lip creases face sideways; a flipped mesh would score ~0.15)
    assert (n[front, 2] > 0).mean() > 0.8 and (n[top, 1] > 0).mean() > 0.95


def test_every_face_labelled_and_regions_nonempty(T):
    assert T.region_names == REGION_NAMES
    assert T.region.shape == (T.mesh.n_faces,)
    assert T.region.min() >= 0 and T.region.max() < len(REGION_NAMES)
    counts = np.bincount(T.region, minlength=len(REGION_NAMES))
    assert (counts > 0).all(), dict(zip(REGION_NAMES, counts))
    # left is the subject's left (+X)
    v = T.mesh.vertices
    for side, sign in (("left", 1), ("right", -1)):
        assert sign * v[_verts_of(T, f"eye_{side}")][:, 0].mean() > 0.02
        assert sign * v[_verts_of(T, f"brow_{side}")][:, 0].mean() > 0.01


def test_bases_and_joints(T):
    V = T.mesh.n_vertices
    assert len(T.identity_names) >= 20 and T.identity_basis.shape == (len(T.identity_names), V, 3)
    assert len(T.expression_names) == 52 and T.expression_basis.shape == (52, V, 3)
    assert {"jawOpen", "eyeBlinkLeft", "mouthSmileRight", "tongueOut"} <= set(T.expression_names)
    for name in REQUIRED_JOINTS:
        assert name in T.skeleton.names
    s = T.skeleton
    assert all(p < j for j, p in enumerate(s.parents))
    R = s.orientations.astype(np.float64)
    assert np.allclose(R @ R.transpose(0, 2, 1), np.eye(3), atol=1e-4)
    assert s.positions[s.index("eye_left")][0] > 0.02 > -0.02 > s.positions[s.index("eye_right")][0]
    W = T.skin_weights
    assert W.shape == (V, len(s.names)) and W.min() >= 0
    assert np.allclose(W.sum(1), 1, atol=1e-5)
    # identity deltas are metre-scale (mm to cm), not decimetres
    mx = np.abs(T.identity_basis).max(axis=(1, 2))
    assert 1e-4 < np.median(mx) < 0.05


def test_jaw_open_moves_chin_not_scalp(T):
    d = np.linalg.norm(T.shape(expression={"jawOpen": 1.0}) - T.mesh.vertices, axis=1)
    assert d[_chin(T)].mean() > 0.005                      # > 5 mm
    assert d[_verts_of(T, "scalp")].max() < 1e-4           # < 0.1 mm


def test_albedo_looks_like_a_face(T):
    a = T.albedo
    assert a.shape[2] == 3 and a.dtype == np.float32 and min(a.shape[:2]) >= 512
    assert 0 <= a.min() and a.max() <= 1

    def mean_colour(region):
        f = T.region == T.region_id(region)
        uv = T.mesh.uv[T.mesh.face_uv[f]].mean(1)
        H, W, _ = a.shape
        return a[((1 - uv[:, 1]) * H).astype(int).clip(0, H - 1),
                 (uv[:, 0] * W).astype(int).clip(0, W - 1)].mean(0)

    skin, lip, brow = mean_colour("skin"), mean_colour("upper_lip"), mean_colour("brow_left")
    assert skin[0] > skin[1] > skin[2]                     # warm skin tone
    assert lip[0] / lip[1] > skin[0] / skin[1]             # lips redder
    assert brow.sum() < skin.sum()                         # brows darker
    assert mean_colour("eye_left").min() > 0.4 or mean_colour("eye_left").mean() > 0.3


def test_lbs_identity_pose(T):
    J = len(T.skeleton.names)
    out = lbs(T.mesh.vertices, T.skeleton, T.skin_weights, np.tile(np.eye(3), (J, 1, 1)))
    assert np.abs(out - T.mesh.vertices).max() < 1e-6


def test_lbs_jaw_rotation_moves_chin_not_scalp(T):
    s = T.skeleton
    R = np.tile(np.eye(3), (len(s.names), 1, 1))
    a = np.radians(15)
    R[s.index("jaw")] = [[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]]
    out = lbs(T.mesh.vertices, s, T.skin_weights, R)
    d = np.linalg.norm(out - T.mesh.vertices, axis=1)
    assert d[_chin(T)].mean() > 0.005
    assert d[_verts_of(T, "scalp")].max() < 1e-6


def test_lbs_translation_of_root_moves_everything(T):
    s = T.skeleton
    J = len(s.names)
    t = np.zeros((J, 3))
    t[s.parents.tolist().index(-1)] = [0.01, 0.0, 0.0]
    out = lbs(T.mesh.vertices, s, T.skin_weights, np.tile(np.eye(3), (J, 1, 1)), t)
    assert np.allclose(out - T.mesh.vertices, [0.01, 0, 0], atol=1e-6)


def test_subdivision_operator_is_affine_and_seam_safe():
    quads = np.array([[0, 1, 2, 3], [1, 4, 5, 2]])
    S, new = quad_subdivision(quads, 6)
    assert S.shape == (6 + 7 + 2, 6) and new.shape == (8, 4)
    assert np.allclose(S.sum(1), 1)
    p = np.random.default_rng(0).normal(size=(6, 3))
    q = S @ p                                               # affine maps commute with S
    assert np.allclose(S @ (p @ np.diag([2, 3, 4]) + 1), q @ np.diag([2, 3, 4]) + 1)
    assert np.allclose(q[6 + 7], p[[0, 1, 2, 3]].mean(0))


def test_cache_round_trip_and_fast_load(T, tmp_path):
    path = tmp_path / "t.npz"
    write_npz(T, path)
    t0 = time.perf_counter()
    U = read_npz(path)
    assert time.perf_counter() - t0 < 2.0
    assert template_info(U) == template_info(T)
    assert np.array_equal(U.identity_basis, T.identity_basis)
    assert cache_path().exists()


def test_template_info(T):
    info = template_info(T)
    assert info["n_vertices"] == T.mesh.n_vertices and info["n_expressions"] == 52
    assert sum(info["regions"].values()) == T.mesh.n_faces
    assert set(REQUIRED_JOINTS) <= set(info["joints"])


def test_unknown_template_name():
    with pytest.raises(InputError, match="unknown template 'foo'"):
        load_template("foo")


def test_corrupt_target_file(tmp_path):
    p = tmp_path / "bad.target"
    p.write_text("12 0.1 oops 0\n")
    with pytest.raises(InputError, match="corrupt target"):
        read_target(p, 100)
    p.write_text("500 0 0 0\n")
    with pytest.raises(InputError, match="out of range"):
        read_target(p, 100)
