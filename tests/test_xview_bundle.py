"""Bundle adjustment on L_xview correspondences (mitsuface.xview_bundle): exact correspondences of
a known surface seen by known cameras bring perturbed cameras back to the truth."""
import numpy as np
import pytest

from mitsuface.camera import Camera
from tests.meshes_for_tests import uv_sphere

YAWS = {"front": 0.0, "left45": 45.0, "right45": -45.0}


def _head(n_lat: int = 24, n_lon: int = 32):
    """A head-sized triaxial ellipsoid with a nose bump: no continuous symmetry, so the mesh prior
    fixes the similarity gauge when no camera is held fixed."""
    from mitsuface.types import Mesh
    m = uv_sphere(n_lat, n_lon, radius=1.0)
    V = m.vertices.astype(np.float64) * (0.075, 0.11, 0.095)
    V[:, 2] += 0.025 * np.exp(-(V[:, 0] ** 2 + V[:, 1] ** 2) / 0.03 ** 2) * (V[:, 2] > 0)
    return Mesh(V.astype(np.float32), m.faces, m.uv, m.face_uv)


def _pairs(mesh, truth: dict, cams: dict, n: int = 1500, seed: int = 0, shared: bool = False):
    """XViewPairs of points on ``mesh`` seen by both truth cameras of each pair, with their exact
    pixels; points / normals as pair_terms gives them (triangulated with ``cams``)."""
    from mitsuface.cross_view import XViewPair, triangulate
    from mitsuface.refine_geometry import SemSamples
    rng = np.random.default_rng(seed)
    V, F = mesh.vertices.astype(np.float64), mesh.faces
    fn = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    fn /= np.linalg.norm(fn, axis=1, keepdims=True)
    out = []
    face0, b0 = rng.integers(0, len(F), 20 * n), rng.dirichlet(np.ones(3), 20 * n)
    for j, k in (("front", "left45"), ("left45", "front"), ("front", "right45"), ("right45", "front")):
        # the same candidate points for every pair when shared (pairs into one view then share
        # sample pixels, as pair_terms' samples on the destination's pixel grid do)
        face, b = (face0, b0) if shared else (rng.integers(0, len(F), 20 * n),
                                              rng.dirichlet(np.ones(3), 20 * n))
        X = np.einsum("nk,nkd->nd", b, V[F[face]])
        seen = np.ones(len(X), bool)
        for v in (j, k):  # facing both cameras (a convex surface: no other occlusion)
            seen &= ((truth[v].center - X) * fn[face]).sum(1) > 0.2 * np.linalg.norm(truth[v].center - X, axis=1)
        face, b, X = face[seen][:n], b[seen][:n], X[seen][:n]
        uj, uk = truth[j].project(X), truth[k].project(X)
        pts = triangulate(cams[j], uj, cams[k], uk)[0]
        out.append(XViewPair(j, k, SemSamples(face.astype(np.int32), b.astype(np.float32), uk), uk, uj,
                             pts, fn[face], np.full(len(X), truth[k].fx / 0.5), {}))
    return out


def _perturbed(cam: Camera, yaw_deg: float, shift_m) -> Camera:
    from mitsuface.xview_bundle import corrected
    return corrected(cam, np.r_[0.0, np.radians(yaw_deg), 0.0, np.asarray(shift_m, float)])


def _rot_err(a: Camera, b: Camera) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(a.R @ b.R.T) - 1) / 2, -1, 1))))


@pytest.mark.parametrize("fixed,merge", [(("front",), False), ((), False), (("front",), True)])
def test_bundle_adjust_recovers_the_cameras(fixed, merge):
    """±45° cameras off by 1.5–2° yaw and 4–6 mm; front exact (and fixed, or free with the mesh
    prior as the only gauge). Exact correspondences and the true surface as the gauge prior: the
    adjusted cameras are within 0.05° and 0.5 mm of the truth, and the reprojection falls to
    ~0 px."""
    from mitsuface.xview_bundle import bundle_adjust
    mesh = _head()
    truth = {v: Camera.orbit(y, 0.0, 0.5, fov_deg=30, width=512, height=512) for v, y in YAWS.items()}
    cams = {"front": truth["front"], "left45": _perturbed(truth["left45"], 1.5, (0.004, -0.002, 0.003)),
            "right45": _perturbed(truth["right45"], -2.0, (-0.003, 0.002, -0.005))}
    pairs = _pairs(mesh, truth, cams, shared=merge)
    for v in ("left45", "right45"):
        assert _rot_err(cams[v], truth[v]) > 1.4
    # the true surface as the gauge: a tight prior may hold it (with none fixed it is the only
    # gauge, and the loose default lets the camera priors of the perturbed views pull it ~0.15°)
    out, info = bundle_adjust(cams, pairs, mesh, fixed=fixed, iters=40, sigma_mesh_m=0.005,
                              merge=merge)
    # tracks: the points front ← left45 and front ← right45 share become one point of 3 views
    assert (info["points_by_views"].get(4, 0) > 100) == merge
    assert info["reprojection_median_px"][0] > 1.0
    assert info["reprojection_median_px"][1] < 0.02
    for v in YAWS:
        assert _rot_err(out[v], truth[v]) < 0.05, (v, _rot_err(out[v], truth[v]))
        assert np.linalg.norm(out[v].center - truth[v].center) < 5e-4
    if fixed:
        assert set(info["views"]) == {"left45", "right45"}
        assert out["front"] is cams["front"]


def test_bundle_adjust_without_free_views_or_points_is_the_identity():
    from mitsuface.xview_bundle import bundle_adjust
    mesh = _head(12, 16)
    truth = {v: Camera.orbit(y, 0.0, 0.5, width=256, height=256) for v, y in YAWS.items()}
    out, info = bundle_adjust(truth, [], mesh)
    assert info["points"] == 0 and all(out[v] is truth[v] for v in YAWS)
    out, info = bundle_adjust(truth, _pairs(mesh, truth, truth, n=200), mesh, fixed=tuple(YAWS))
    assert info["views"] == {} and all(out[v] is truth[v] for v in YAWS)


def _direction_err_deg(a: Camera, b: Camera, ref_a: Camera, ref_b: Camera) -> float:
    """Angle (deg) between the baselines a − ref_a and b − ref_b (camera centres): the relative
    position up to the scale, which photos cannot fix."""
    u, w = a.center - ref_a.center, b.center - ref_b.center
    return float(np.degrees(np.arccos(np.clip(u @ w / np.linalg.norm(u) / np.linalg.norm(w), -1, 1))))


def test_a_loose_mesh_prior_keeps_a_wrong_relief_out_of_the_cameras():
    """The gauge prior's mesh has its relief 15 % too deep (a start mesh is never the truth).
    Exact correspondences, front fixed. At σ_mesh 5 mm the prior's relief bends the ±45° cameras
    (> 0.3° off: two views about one axis leave rotation and relief in a soft trade-off); at
    50 mm the correspondences rule: rotations within 0.05°, baselines' directions within 0.1°
    (their length is the scale, which the photos cannot fix)."""
    from mitsuface.types import Mesh
    from mitsuface.xview_bundle import bundle_adjust
    mesh = _head()
    V = mesh.vertices.astype(np.float64).copy()
    V[:, 2] *= 1.15
    deep = Mesh(V.astype(np.float32), mesh.faces, mesh.uv, mesh.face_uv)
    truth = {v: Camera.orbit(y, 0.0, 0.5, fov_deg=30, width=512, height=512) for v, y in YAWS.items()}
    cams = {"front": truth["front"], "left45": _perturbed(truth["left45"], 1.5, (0.004, -0.002, 0.003)),
            "right45": _perturbed(truth["right45"], -2.0, (-0.003, 0.002, -0.005))}
    pairs = _pairs(mesh, truth, cams)
    tight, _ = bundle_adjust(cams, pairs, deep, fixed=("front",), iters=60, sigma_mesh_m=0.005, merge=False)
    loose, info = bundle_adjust(cams, pairs, deep, fixed=("front",), iters=60, sigma_mesh_m=0.05, merge=False)
    assert info["reprojection_median_px"][1] < 0.01
    for v in ("left45", "right45"):
        assert _rot_err(tight[v], truth[v]) > 0.3
        assert _rot_err(loose[v], truth[v]) < 0.05
        assert _direction_err_deg(loose[v], truth[v], loose["front"], truth["front"]) < 0.1


def test_regauge_undoes_a_similarity_of_all_cameras():
    """Every camera moved by one similarity of the world (0.8°, 6 mm, scale 1.02): regauge onto
    the original cameras over the head's points brings each back (≤ 0.01 px, ≤ 0.01°)."""
    from mitsuface.xview_bundle import _rot, regauge
    X = _head(12, 16).vertices.astype(np.float64)
    ref = {v: Camera.orbit(y, 0.0, 0.5, width=512, height=512) for v, y in YAWS.items()}
    RS, tS, s = _rot(np.radians([0.3, -0.7, 0.2])), np.array([0.004, -0.003, 0.003]), 1.02
    # x = K (R X + t) of the head moved by S⁻¹: cameras R' = R RSᵀ, t' = s t − R RSᵀ tS
    moved = {v: Camera(c.K, c.width, c.height, c.R @ RS.T, s * c.t - c.R @ RS.T @ tS) for v, c in ref.items()}
    out, info = regauge(moved, ref, X)
    assert info["px_to_ref_median"][0] > 3.0 and info["px_to_ref_median"][1] < 0.01
    for v in YAWS:
        assert _rot_err(out[v], ref[v]) < 0.01
        assert np.abs(out[v].project(X) - ref[v].project(X)).max() < 0.01


def test_regauge_translation_only_keeps_the_orientations():
    """regauge(rotation=False): the same moved cameras keep their rotations exactly; a pure
    shift and scale of the world is undone (≤ 0.01 px), a rotation is not (the px residual
    stays)."""
    from mitsuface.xview_bundle import _rot, regauge
    X = _head(12, 16).vertices.astype(np.float64)
    ref = {v: Camera.orbit(y, 0.0, 0.5, width=512, height=512) for v, y in YAWS.items()}
    tS, s = np.array([0.004, -0.003, 0.003]), 1.02
    shifted = {v: Camera(c.K, c.width, c.height, c.R, s * c.t - c.R @ tS) for v, c in ref.items()}
    out, info = regauge(shifted, ref, X, rotation=False)
    assert info["rotation_deg"] == 0.0 and info["px_to_ref_median"][1] < 0.01
    for v in YAWS:
        assert np.array_equal(out[v].R, shifted[v].R)
        assert np.abs(out[v].project(X) - ref[v].project(X)).max() < 0.01
    RS = _rot(np.radians([0.3, -0.7, 0.2]))
    turned = {v: Camera(c.K, c.width, c.height, c.R @ RS.T, c.t) for v, c in ref.items()}
    out, info = regauge(turned, ref, X, rotation=False)
    for v in YAWS:
        assert np.array_equal(out[v].R, turned[v].R)
    assert info["px_to_ref_median"][1] > 0.5


def test_regauge_auto_keeps_the_bundle_orientation_only_past_the_limit():
    """regauge_auto: cameras turned together by 0.5° (under AUTO_REGAUGE_DEG = 1°) are turned
    back like the similarity does; turned by 2° they keep their rotations exactly (translation and
    scale only), and the info says which mode and how far the similarity would have turned."""
    from mitsuface.xview_bundle import AUTO_REGAUGE_DEG, _rot, regauge_auto
    X = _head(12, 16).vertices.astype(np.float64)
    ref = {v: Camera.orbit(y, 0.0, 0.5, width=512, height=512) for v, y in YAWS.items()}
    axis = np.array([0.3, -0.9, 0.3]) / np.linalg.norm([0.3, -0.9, 0.3])
    for deg, mode in ((0.5, "similarity"), (2.0, "translation")):
        RS = _rot(np.radians(deg) * axis)
        turned = {v: Camera(c.K, c.width, c.height, c.R @ RS.T, c.t) for v, c in ref.items()}
        out, info = regauge_auto(turned, ref, X)
        assert info["mode"] == mode
        assert abs(info["similarity_rotation_deg"] - deg) < 0.01
        assert (info["similarity_rotation_deg"] > AUTO_REGAUGE_DEG) == (mode == "translation")
        for v in YAWS:
            if mode == "similarity":
                assert _rot_err(out[v], ref[v]) < 0.01
            else:
                assert np.array_equal(out[v].R, turned[v].R)


def test_regauge_average_turns_half_way():
    """regauge(rotation=0.5): cameras turned together by 1.6° end turned by 0.8° (half the
    similarity's rotation, about the same axis), and the px residual sits between the full
    similarity's (≈ 0) and translation only's."""
    from mitsuface.xview_bundle import _rot, regauge
    X = _head(12, 16).vertices.astype(np.float64)
    ref = {v: Camera.orbit(y, 0.0, 0.5, width=512, height=512) for v, y in YAWS.items()}
    RS = _rot(np.radians(1.6) * np.array([0.0, 1.0, 0.0]))
    turned = {v: Camera(c.K, c.width, c.height, c.R @ RS.T, c.t) for v, c in ref.items()}
    px = {}
    for a in (0.0, 0.5, 1.0):
        out, info = regauge(turned, ref, X, rotation=a)
        px[a] = info["px_to_ref_median"][1]
        for v in YAWS:
            assert abs(_rot_err(out[v], ref[v]) - 1.6 * (1 - a)) < 0.02
        if a > 0:
            assert abs(info["similarity_rotation_deg"] - 1.6) < 0.01
    assert px[1.0] < 0.01 < px[0.5] < px[0.0]
    with pytest.raises(ValueError, match="fraction"):
        regauge(turned, ref, X, rotation=1.5)


def test_regauge_robust_is_not_dragged_by_one_misaligned_camera():
    """The bundle's cameras are the truth turned together by 1.2°; the aligned (reference)
    cameras are the truth, except right45, which the alignment turned 12° (seed 54's right45 was
    9.2° off). The plain similarity turns every camera part of the way to that one (> 3° off the
    truth); robust finds that leaving right45 out turns the fit by more than ROBUST_DROP_DEG, fits
    on the other two and puts all three, right45 too, within 0.05° of the truth. With every
    reference camera off by its own ≤ 1° instead, nothing is dropped and robust is the plain fit."""
    from mitsuface.xview_bundle import ROBUST_DROP_DEG, _rot, regauge
    X = _head(12, 16).vertices.astype(np.float64)
    truth = {v: Camera.orbit(y, 0.0, 0.5, width=512, height=512) for v, y in YAWS.items()}
    RS = _rot(np.radians(1.2) * np.array([0.2, 1.0, -0.1]) / np.linalg.norm([0.2, 1.0, -0.1]))
    bundle = {v: Camera(c.K, c.width, c.height, c.R @ RS.T, c.t) for v, c in truth.items()}

    def turned(c, deg):
        return Camera(c.K, c.width, c.height, _rot(np.radians(deg)) @ c.R, c.t)
    ref = dict(truth, right45=turned(truth["right45"], [0.0, 12.0, 0.0]))
    plain, _ = regauge(bundle, ref, X)
    robust, info = regauge(bundle, ref, X, robust=True)
    assert info["robust_dropped"] == "right45"
    assert info["robust_shift_deg"]["right45"] > ROBUST_DROP_DEG
    assert min(_rot_err(plain[v], truth[v]) for v in YAWS) > 3.0
    for v in YAWS:
        assert _rot_err(robust[v], truth[v]) < 0.05, v
    jitter = {"front": [0.5, -0.6, 0.2], "left45": [-0.4, 0.7, 0.3], "right45": [0.3, 0.4, -0.8]}
    ref = {v: turned(c, jitter[v]) for v, c in truth.items()}
    plain, p_info = regauge(bundle, ref, X)
    robust, info = regauge(bundle, ref, X, robust=True)
    assert info["robust_dropped"] is None and max(info["robust_shift_deg"].values()) < ROBUST_DROP_DEG
    for v in YAWS:
        assert np.array_equal(robust[v].R, plain[v].R) and np.array_equal(robust[v].t, plain[v].t)


def test_icp_regauge_puts_the_cameras_where_the_structure_fits_the_mesh():
    """The three truth cameras and a structure of surface points all moved by one rigid map
    (1.2°, 4 mm: the common error the landmark cameras leave): the structure projects through the
    moved cameras where the surface does through the truth. icp_regauge lays it back on the
    mesh and brings every camera within 0.02° and 0.1 mm of the truth. structure_moved carries a
    structure through a similarity re-gauge (the same pixels in every camera)."""
    from mitsuface.xview_bundle import _rot, icp_regauge, regauge, structure_moved
    mesh = _head(32, 48)
    truth = {v: Camera.orbit(y, 0.0, 0.5, width=512, height=512) for v, y in YAWS.items()}
    rng = np.random.default_rng(3)
    V, F = mesh.vertices.astype(np.float64), mesh.faces
    X = np.einsum("nk,nkd->nd", rng.dirichlet(np.ones(3), 3000), V[F[rng.integers(0, len(F), 3000)]])
    X = X[X[:, 2] > -0.02]                                   # the part the photos see
    RS, tS = _rot(np.radians(1.2) * np.array([0.3, 1.0, -0.2]) / np.linalg.norm([0.3, 1.0, -0.2])), \
        np.array([0.003, -0.002, 0.0025])
    Y = X @ RS.T + tS
    moved = {v: Camera(c.K, c.width, c.height, c.R @ RS.T, c.t - c.R @ RS.T @ tS) for v, c in truth.items()}
    for v in YAWS:
        assert np.abs(moved[v].project(Y) - truth[v].project(X)).max() < 1e-6
        assert _rot_err(moved[v], truth[v]) > 1.1
    out, info = icp_regauge(moved, mesh, Y)
    assert abs(info["rotation_deg"] - 1.2) < 0.05
    for v in YAWS:
        assert _rot_err(out[v], truth[v]) < 0.02, v
        assert np.linalg.norm(out[v].center - truth[v].center) < 1e-4, v
    sim, rg = regauge(moved, truth, X)
    Z = structure_moved(moved, sim, Y, rg["scale"])
    for v in YAWS:
        assert np.abs(sim[v].project(Z) - moved[v].project(Y)).max() < 1e-6


def test_bundle_cameras_icp_is_not_held_to_the_aligned_cameras_common_error():
    """Exact correspondences of the truth cameras; the input (aligned) cameras share a 1.5° turn
    and 3 mm shift plus their own 0.3–0.5° (the alignment's error relative to the head). "robust"
    re-gauges the bundle onto their mean and keeps the shared turn (> 1°); "icp" lays the bundle's
    triangulated structure on the mesh and ends within 0.05° and 1 mm of the truth (measured:
    robust 1.50°, 13–15 mm; icp 0.015°, 0.4–0.5 mm); "icp_average" half-way (0.75°, 7 mm:
    within 0.05° of half the robust error, and half-way between the two camera centres)."""
    from mitsuface.xview_bundle import _rot, bundle_cameras
    mesh = _head(32, 48)
    truth = {v: Camera.orbit(y, 0.0, 0.5, fov_deg=30, width=512, height=512) for v, y in YAWS.items()}
    RS, tS = _rot(np.radians(1.5) * np.array([0.2, 1.0, 0.1]) / np.linalg.norm([0.2, 1.0, 0.1])), \
        np.array([0.002, 0.002, -0.002])
    own = {"front": [0.3, 0.0, 0.0], "left45": [0.0, -0.4, 0.2], "right45": [-0.2, 0.3, 0.0]}
    cams = {v: Camera(c.K, c.width, c.height, _rot(np.radians(own[v])) @ c.R @ RS.T,
                      c.t - c.R @ RS.T @ tS) for v, c in truth.items()}
    pairs = _pairs(mesh, truth, cams, shared=True)
    robust, _ = bundle_cameras(mesh, cams, pairs, regauge_mode="robust")
    icp, info = bundle_cameras(mesh, cams, pairs, regauge_mode="icp")
    assert info["regauge"]["mode"] == "icp" and info["regauge"]["icp"]["points"] > 1000
    assert max(_rot_err(robust[v], truth[v]) for v in YAWS) > 1.0
    for v in YAWS:
        assert _rot_err(icp[v], truth[v]) < 0.05, (v, _rot_err(icp[v], truth[v]))
        assert np.linalg.norm(icp[v].center - truth[v].center) < 1e-3, v
    half, info = bundle_cameras(mesh, cams, pairs, regauge_mode="icp_average")
    assert info["regauge"]["icp"]["fraction"] == 0.5
    for v in YAWS:
        assert abs(_rot_err(half[v], truth[v]) - 0.5 * _rot_err(robust[v], truth[v])) < 0.05, v
        assert np.linalg.norm(half[v].center - 0.5 * (robust[v].center + icp[v].center)) < 1e-3, v


def test_scatter_sum_is_np_add_at():
    """_scatter_sum (one bincount per component) gives np.add.at's sums to the last bit, with a
    prior row per bin first (as bundle_adjust accumulates the point blocks)."""
    from mitsuface.xview_bundle import _scatter_sum
    rng = np.random.default_rng(3)
    for shape in [(4000, 6, 6), (4000, 3), (9,)]:
        idx, val = rng.integers(0, 30, shape[0]), rng.normal(size=shape)
        want = np.zeros((30,) + shape[1:])
        np.add.at(want, idx, val)
        assert np.array_equal(_scatter_sum(idx, val, 30), want)
        init = rng.normal(size=(30,) + shape[1:])
        want = init.copy()
        np.add.at(want, idx, val)
        got = _scatter_sum(np.concatenate([np.arange(30), idx]), np.concatenate([init, val]), 30)
        assert np.array_equal(got, want)
