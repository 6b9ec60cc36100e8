"""ICT-FaceKit template: counts, UVs, regions, rig, bad input, cache and save/load round trip.

Uses the (not shipped) ICT data in ``../shared/ict-facekit`` or ``$MITSUFACE_ICT``; skips when absent.
"""
import os
from pathlib import Path

import numpy as np
import pytest

from mitsuface.errors import InputError
from mitsuface.load_ict import JSON_NAME, NPZ_NAME, OBJ_NAME, cache_path, load_ict
from mitsuface.template_io import load_template_npz, save_template_npz
from mitsuface.types import REGION_NAMES, REQUIRED_JOINTS

ICT = Path(os.environ.get("MITSUFACE_ICT", Path(__file__).parents[2] / "shared" / "ict-facekit"))
pytestmark = pytest.mark.skipif(not (ICT / OBJ_NAME).is_file(), reason=f"no ICT-FaceKit at {ICT}")


@pytest.fixture(scope="module")
def tpl(tmp_path_factory):
    mp = pytest.MonkeyPatch()
    mp.setenv("MITSUFACE_ASSETS", str(tmp_path_factory.mktemp("assets")))
    yield load_ict(ICT)
    mp.undo()


def test_counts(tpl):
    assert tpl.mesh.n_vertices > 20_000
    assert len(tpl.expression_names) == 53 and tpl.expression_basis.shape[0] == 53
    assert len(tpl.identity_names) == 100 and tpl.identity_names[0] == "identity_000"
    assert tpl.identity_basis.shape == (100, tpl.mesh.n_vertices, 3)
    assert tpl.mesh.faces.max() < tpl.mesh.n_vertices
    assert len(np.unique(tpl.mesh.faces)) == tpl.mesh.n_vertices        # no unused vertices


def test_units_axes_origin(tpl):
    v = tpl.mesh.vertices
    assert 0.15 < np.ptp(v[:, 0]) < 0.4                                   # metres, not cm
    nose_tip = v[tpl.info["landmark_vertices"][30]]
    assert nose_tip[2] > 0.08 and abs(nose_tip[0]) < 1e-4                # face looks along +Z
    assert np.allclose(tpl.skeleton.positions[tpl.skeleton.index("head")], 0, atol=1e-6)
    # outward CCW orientation: the nose faces' normals point forwards
    f = tpl.mesh.faces[tpl.region == tpl.region_id("nose")]
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    assert n[:, 2].sum() > 0


def test_uvs(tpl):
    assert tpl.mesh.uv.min() >= 0 and tpl.mesh.uv.max() <= 1
    assert tpl.albedo.shape == (1024, 1024, 3) and tpl.albedo.dtype == np.float32
    assert 0 <= tpl.albedo.min() and tpl.albedo.max() <= 1


def test_regions(tpl):
    assert tpl.region_names == REGION_NAMES
    assert tpl.region.shape == (tpl.mesh.n_faces,)
    assert tpl.region.min() >= 0 and tpl.region.max() < len(REGION_NAMES)
    counts = np.bincount(tpl.region, minlength=len(REGION_NAMES))
    assert (counts > 0).all(), dict(zip(REGION_NAMES, counts))
    v, f = tpl.mesh.vertices, tpl.mesh.faces
    c = v[f].mean(1)
    for side, sign in (("left", 1), ("right", -1)):                      # left = subject's = +X
        for kind in ("eye", "brow"):
            assert (sign * c[tpl.region == tpl.region_id(f"{kind}_{side}"), 0] > 0).all()
    up = c[tpl.region == tpl.region_id("upper_lip"), 1].mean()
    assert up > c[tpl.region == tpl.region_id("lower_lip"), 1].mean()


def test_jaw_open_moves_chin_not_scalp(tpl):
    d = np.linalg.norm(tpl.expression_basis[tpl.expression_names.index("jawOpen")], axis=1)
    chin = tpl.info["landmark_vertices"][8]
    assert d[chin] > 0.005
    scalp = np.unique(tpl.mesh.faces[tpl.region == tpl.region_id("scalp")])
    assert d[scalp].max() < 1e-4


def test_skeleton_and_weights(tpl):
    sk = tpl.skeleton
    assert set(REQUIRED_JOINTS) <= set(sk.names)
    assert all(p < i for i, p in enumerate(sk.parents))
    v, f = tpl.mesh.vertices, tpl.mesh.faces
    for side in ("left", "right"):
        ball = np.unique(f[tpl.region == tpl.region_id(f"eye_{side}")])
        ball = ball[tpl.skin_weights[ball, sk.index(f"eye_{side}")] == 1]
        centre = sk.positions[sk.index(f"eye_{side}")]
        r = np.linalg.norm(v[ball] - centre, axis=1)
        assert len(ball) > 1000 and r.max() < 0.02 and r.min() > 0.005    # centre inside ball
    W = tpl.skin_weights
    assert W.shape == (tpl.mesh.n_vertices, len(sk.names)) and W.min() >= 0
    assert np.allclose(W.sum(1), 1, atol=1e-5)
    chin = tpl.info["landmark_vertices"][8]
    assert W[chin, sk.index("jaw")] > 0.5
    assert W[np.argmin(v[:, 1]), sk.index("neck")] == pytest.approx(1.0)


def test_save_load_round_trip(tpl, tmp_path):
    path = save_template_npz(tpl, tmp_path / "t.npz")
    back = load_template_npz(path)
    assert back.name == tpl.name and back.info == tpl.info
    for a in ("region_names", "identity_names", "expression_names"):
        assert getattr(back, a) == getattr(tpl, a)
    assert back.skeleton.names == tpl.skeleton.names
    for a, b in [(back.mesh.vertices, tpl.mesh.vertices), (back.mesh.faces, tpl.mesh.faces),
                 (back.mesh.uv, tpl.mesh.uv), (back.mesh.face_uv, tpl.mesh.face_uv),
                 (back.region, tpl.region), (back.identity_basis, tpl.identity_basis),
                 (back.expression_basis, tpl.expression_basis), (back.albedo, tpl.albedo),
                 (back.skin_weights, tpl.skin_weights),
                 (back.skeleton.parents, tpl.skeleton.parents),
                 (back.skeleton.positions, tpl.skeleton.positions),
                 (back.skeleton.orientations, tpl.skeleton.orientations)]:
        assert a.dtype == b.dtype and np.array_equal(a, b)


def test_cache_is_used_and_damaged_cache_rebuilt(tpl, monkeypatch, tmp_path):
    monkeypatch.setenv("MITSUFACE_ASSETS", str(tmp_path))
    path = cache_path(ICT)
    assert not path.exists()
    path.parent.mkdir(parents=True)
    path.write_bytes(b"not a zip")
    t = load_ict(ICT)                                                     # rebuilds
    assert np.array_equal(t.mesh.vertices, tpl.mesh.vertices)
    assert load_template_npz(path).mesh.n_faces == tpl.mesh.n_faces       # rewritten


def _folder_with(tmp_path, **replace):
    """tmp folder linking the real ICT files, except those given as bytes in ``replace``."""
    for name in (OBJ_NAME, NPZ_NAME, JSON_NAME):
        key = {OBJ_NAME: "obj", NPZ_NAME: "npz", JSON_NAME: "json"}[name]
        if key in replace:
            (tmp_path / name).write_bytes(replace[key])
        else:
            (tmp_path / name).symlink_to(ICT / name)
    return tmp_path


@pytest.fixture
def no_cache(monkeypatch, tmp_path_factory):
    monkeypatch.setenv("MITSUFACE_ASSETS", str(tmp_path_factory.mktemp("assets")))


def test_missing_folder(tmp_path, no_cache):
    with pytest.raises(InputError, match="does not exist"):
        load_ict(tmp_path / "nope")


def test_empty_folder(tmp_path, no_cache):
    with pytest.raises(InputError, match=OBJ_NAME):
        load_ict(tmp_path)


def test_corrupt_obj(tmp_path, no_cache):
    folder = _folder_with(tmp_path, obj=b"v 1 2 x\nvt 0 0\nf 1/1 1/1 1/1\n")
    with pytest.raises(InputError, match=f"{OBJ_NAME}.*corrupt") as e:
        load_ict(folder)
    assert "\n" not in str(e.value)


def test_binary_garbage_obj(tmp_path, no_cache):
    folder = _folder_with(tmp_path, obj=bytes(range(256)) * 10)
    with pytest.raises(InputError, match=OBJ_NAME):
        load_ict(folder)


def test_truncated_npz(tmp_path, no_cache):
    with open(ICT / NPZ_NAME, "rb") as fh:
        head = fh.read(1 << 20)
    folder = _folder_with(tmp_path, npz=head)
    with pytest.raises(InputError, match=f"{NPZ_NAME}.*(truncated|unreadable)"):
        load_ict(folder)


def test_npz_shape_mismatch(tmp_path, no_cache):
    import io
    buf = io.BytesIO()
    np.savez(buf, neutral=np.zeros((10, 3), np.float32), identity=np.zeros((2, 10, 3)),
             expression=np.zeros((1, 10, 3)), expression_names=np.array(["jawOpen"]))
    folder = _folder_with(tmp_path, npz=buf.getvalue())
    with pytest.raises(InputError, match=f"{NPZ_NAME}.*'neutral' has shape \\(10, 3\\)"):
        load_ict(folder)


def test_corrupt_json(tmp_path, no_cache):
    folder = _folder_with(tmp_path, json=b"{not json")
    with pytest.raises(InputError, match=JSON_NAME):
        load_ict(folder)


def test_template_npz_bad_input(tmp_path):
    with pytest.raises(InputError, match="does not exist"):
        load_template_npz(tmp_path / "missing.npz")
    (tmp_path / "junk.npz").write_bytes(b"junk")
    with pytest.raises(InputError, match="junk.npz"):
        load_template_npz(tmp_path / "junk.npz")
    np.savez(tmp_path / "other.npz", a=np.zeros(3))
    with pytest.raises(InputError, match="not a template archive"):
        load_template_npz(tmp_path / "other.npz")
