"""Evaluation harness: synthetic ground truth with known answers (mitsuface.evaluate)."""
import json
import subprocess
import sys

import cv2
import numpy as np
import pytest
import trimesh

from mitsuface import evaluate as ev
from mitsuface.errors import InputError
from mitsuface.types import REGION_NAMES, Mesh


def _mesh(v, f):
    f = np.asarray(f, np.int32)
    return Mesh(np.asarray(v, np.float32), f, np.zeros((1, 2), np.float32), np.zeros_like(f))


def _random_rotation(rng, max_deg=180.0):
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    return ev._rodrigues(axis * np.deg2rad(rng.uniform(0.5, 1.0) * max_deg))


@pytest.fixture(scope="module")
def head():
    """Ellipsoidal 'head' (metres, face along +Z) with a nose bump: rigidly well posed."""
    s = trimesh.creation.icosphere(subdivisions=5)
    v = s.vertices * [0.075, 0.10, 0.09]
    front = np.clip(v[:, 2] / 0.09, 0, 1)
    v[:, 2] += 0.025 * front ** 4 * np.exp(-(v[:, 0] ** 2 + (v[:, 1] + 0.01) ** 2) / (2 * 0.012 ** 2))
    v[:, 1] += 0.01 * np.maximum(v[:, 0], 0) / 0.075  # break the left/right symmetry a little
    return _mesh(v, s.faces)


def _head_labels(m):
    """Geometric stand-in for a template's per-vertex REGION_NAMES labels."""
    v = m.vertices.astype(np.float64)
    nose_tip = v[np.argmax(v[:, 2])]
    d = v - nose_tip
    lab = np.full(len(v), REGION_NAMES.index("skin"))
    lab[v[:, 1] > 0.06] = REGION_NAMES.index("scalp")
    lab[v[:, 1] < -0.085] = REGION_NAMES.index("neck")
    lab[(np.abs(v[:, 0]) > 0.068) & (np.abs(v[:, 2]) < 0.02) & (np.abs(v[:, 1]) < 0.03)] = \
        REGION_NAMES.index("ears")
    lab[np.linalg.norm(d, axis=1) < 0.02] = REGION_NAMES.index("nose")
    lips = (v[:, 2] > 0.04) & (np.abs(v[:, 0]) < 0.025)
    lab[lips & (d[:, 1] > -0.050) & (d[:, 1] <= -0.040)] = REGION_NAMES.index("upper_lip")
    lab[lips & (d[:, 1] > -0.060) & (d[:, 1] <= -0.050)] = REGION_NAMES.index("lower_lip")
    return lab, nose_tip


# ----------------------------------------------------------------------------- alignment
def test_umeyama_recovers_similarity():
    rng = np.random.default_rng(0)
    P = rng.normal(size=(12, 3)) * 0.05
    R, t, s = _random_rotation(rng), rng.normal(size=3) * 0.1, 1.3
    R2, t2, s2 = ev.align_rigid_landmarks(P, s * P @ R.T + t, scale=True)
    assert np.allclose(R2, R, atol=1e-10) and np.allclose(t2, t, atol=1e-10)
    assert abs(s2 - s) < 1e-10
    R3, t3 = ev.align_rigid_landmarks(P, P @ R.T + t)
    assert np.allclose(R3, R, atol=1e-10) and np.allclose(t3, t, atol=1e-10)
    with pytest.raises(InputError, match="at least 3"):
        ev.align_rigid_landmarks(P[:2], P[:2])


def test_closest_point_matches_trimesh_reference():
    rng = np.random.default_rng(1)
    tri = rng.normal(size=(5000, 3, 3))
    p = rng.normal(size=(5000, 3)) * 2
    mine = ev._closest_on_triangles(p, tri[:, 0], tri[:, 1], tri[:, 2])
    ref = trimesh.triangles.closest_point(tri, p)
    assert np.abs(np.linalg.norm(mine - p, axis=1) - np.linalg.norm(ref - p, axis=1)).max() < 1e-12


def test_scan_to_mesh_exact_against_brute_force(head):
    rng = np.random.default_rng(2)
    q = rng.normal(size=(200, 3)) * 0.08
    tri = head.vertices.astype(np.float64)[head.faces]
    brute = np.array([np.linalg.norm(trimesh.triangles.closest_point(tri, np.repeat(p[None], len(tri), 0))
                                     - p, axis=1).min() for p in q])
    got = ev.scan_to_mesh(q, head.vertices, head.faces)
    assert np.abs(got - brute).max() < 1e-12


# ----------------------------------------------------------------------------- geometry
def test_self_evaluation_is_zero(head):
    out = ev.evaluate_geometry(head, head)
    assert out["median_mm"] < 1e-4 and out["p95_mm"] < 1e-4
    assert out["n"] > 1000
    json.dumps(out, allow_nan=False)


def test_random_rigid_transform_is_undone(head):
    rng = np.random.default_rng(3)
    R, t = _random_rotation(rng), np.array([0.05, -0.02, 0.1])
    moved = head.with_vertices(head.vertices.astype(np.float64) @ R.T + t)
    lm_idx = rng.choice(head.n_vertices, 12, replace=False)
    truth_lm, pred_lm = head.vertices[lm_idx], moved.vertices[lm_idx]
    start = ev.evaluate_geometry(moved, head, icp_iters=0)
    assert start["median_mm"] > 20                      # the start was far off
    out = ev.evaluate_geometry(moved, head, truth_lm, pred_lm)
    assert out["median_mm"] < 0.005 and out["p95_mm"] < 0.005
    assert out["alignment"]["landmark_rmse_mm"] < 0.01


def test_icp_alone_and_noisy_landmarks(head):
    rng = np.random.default_rng(4)
    R = ev._rodrigues(np.deg2rad(4.0) * np.array([0.3, 0.9, 0.3]) / np.linalg.norm([0.3, 0.9, 0.3]))
    moved = head.with_vertices(head.vertices.astype(np.float64) @ R.T + [0.004, -0.003, 0.002])
    assert ev.evaluate_geometry(moved, head, icp_iters=0)["median_mm"] > 2
    assert ev.evaluate_geometry(moved, head)["median_mm"] < 0.01       # ICP from identity
    lm_idx = rng.choice(head.n_vertices, 10, replace=False)
    noisy = moved.vertices[lm_idx] + rng.normal(size=(10, 3)) * 0.002  # 2 mm landmark noise
    out = ev.evaluate_geometry(moved, head, head.vertices[lm_idx], noisy)
    assert out["alignment"]["landmark_rmse_mm"] > 1
    assert out["median_mm"] < 0.01


@pytest.mark.parametrize("rotate_truth", [False, True])
def test_sphere_one_millimetre(rotate_truth):
    r = 0.1
    pred = trimesh.creation.icosphere(subdivisions=6, radius=r)
    truth = trimesh.creation.icosphere(subdivisions=6, radius=r + 0.001)
    tv = truth.vertices
    if rotate_truth:  # truth vertices land mid-facet: adds the facet sagitta (≈ 4.5 µm max)
        tv = tv @ _random_rotation(np.random.default_rng(5)).T
    d = ev.scan_to_mesh(tv, pred.vertices, pred.faces) * 1000
    assert abs(np.median(d) - 1.0) < 0.01 and d.min() > 0.9999 and d.max() < 1.01
    # through the protocol with alignment disabled (ICP on a 95 mm cap of a larger sphere
    # would legitimately slide the smaller sphere forward into the cap)
    out = ev.evaluate_geometry(_mesh(pred.vertices, pred.faces), _mesh(tv, truth.faces),
                               nose_tip=[0, 0, r + 0.001], icp_iters=0)
    assert abs(out["median_mm"] - 1.0) < 0.01
    assert abs(out["mean_mm"] - 1.0) < 0.01 and out["p95_mm"] < 1.01


def _grid(half, n, z):
    x = np.linspace(-half, half, n)
    X, Y = np.meshgrid(x, x)
    v = np.stack([X.ravel(), Y.ravel(), np.full(X.size, z)], 1)
    i = np.arange(n * n).reshape(n, n)
    a, b, c, d = i[:-1, :-1].ravel(), i[:-1, 1:].ravel(), i[1:, :-1].ravel(), i[1:, 1:].ravel()
    return v, np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)])


def test_known_translation_without_alignment():
    pv, pf = _grid(0.15, 31, 0.0)
    tv, tf = _grid(0.08, 41, 0.0)
    tv = tv + [0.007, -0.003, 0.0025]                   # in-plane shift + 2.5 mm off the plane
    out = ev.evaluate_geometry(_mesh(pv, pf), _mesh(tv, tf), nose_tip=tv[len(tv) // 2],
                               icp_iters=0)
    assert abs(out["median_mm"] - 2.5) < 1e-4 and out["std_mm"] < 1e-4


def test_regions(head):
    lab, nose_tip = _head_labels(head)
    reg = ev.evaluation_regions(lab, REGION_NAMES, head.vertices, nose_tip)
    assert set(reg) == set(ev.EVAL_REGIONS)
    v = head.vertices.astype(np.float64)
    assert np.array_equal(reg["nose"], lab == REGION_NAMES.index("nose"))
    assert np.array_equal(reg["ears"], lab == REGION_NAMES.index("ears"))
    for k, m in reg.items():
        assert m.dtype == bool and m.shape == (head.n_vertices,) and m.any(), k
    assert reg["central_face"][np.argmax(v[:, 2])]
    assert np.all(np.abs(v[reg["cheeks_side"], 0] - nose_tip[0]) > 0.045)
    assert not (reg["cheeks_side"] & reg["jaw_profile"]).any()
    assert np.all(v[reg["jaw_profile"], 1] < nose_tip[1] - 0.03)
    out = ev.evaluate_geometry(head, head, truth_regions=reg)
    assert set(out["regions"]) == set(reg)
    assert all(r["n"] > 0 and r["median_mm"] < 1e-4 for r in out["regions"].values())


def test_template_regions(head):
    from types import SimpleNamespace

    lab, _ = _head_labels(head)
    face_lab = lab[head.faces[:, 0]]                 # per-face labels, as a Template stores them
    tpl = SimpleNamespace(mesh=head, region=face_lab, region_names=REGION_NAMES)
    reg = ev.template_regions(tpl)
    assert set(reg) == set(ev.EVAL_REGIONS) and all(m.any() for m in reg.values())


def test_vertex_labels_majority():
    faces = np.array([[0, 1, 2], [0, 2, 3], [0, 3, 4]])
    assert ev.vertex_labels(faces, [5, 2, 2], 6).tolist() == [2, 5, 2, 2, 2, -1]


def test_bad_geometry_input(head):
    empty = _mesh(np.zeros((0, 3)), np.zeros((0, 3)))
    with pytest.raises(InputError, match="pred_mesh: mesh is empty"):
        ev.evaluate_geometry(empty, head)
    with pytest.raises(InputError, match="truth_mesh: mesh is empty"):
        ev.evaluate_geometry(head, empty)
    with pytest.raises(InputError, match="region 'nose'"):
        ev.evaluate_geometry(head, head, truth_regions={"nose": np.ones(3, bool)})
    with pytest.raises(InputError, match="no truth vertex"):
        ev.evaluate_geometry(head, head, nose_tip=[5, 5, 5])


# ----------------------------------------------------------------------------- texture
def _albedo(seed=0, hw=(48, 64)):
    rng = np.random.default_rng(seed)
    base = np.array([0.55, 0.35, 0.25])
    return np.clip(base * (0.7 + 0.6 * rng.random(hw + (3,))), 0, 1).astype(np.float32)


def test_texture_identical_and_scaled():
    a = _albedo()
    mask = np.ones(a.shape[:2], bool)
    mask[:5] = False
    same = ev.evaluate_texture(a, a, mask)
    assert same["delta_e2000_mean"] < 1e-6 and same["psnr_db"] == ev.PSNR_CAP_DB
    assert same["n_texels"] == mask.sum()
    scaled = ev.evaluate_texture(2 * a, a, mask)
    assert scaled["delta_e2000_mean"] < 1e-4 and scaled["psnr_db"] > 80
    assert np.allclose(scaled["gain"], 0.5, atol=1e-6)
    other = ev.evaluate_texture(_albedo(1), a, mask)
    assert other["delta_e2000_mean"] > 2 and other["psnr_db"] < 40
    json.dumps(other, allow_nan=False)


def test_texture_bad_input():
    a = _albedo()
    with pytest.raises(InputError, match="must match"):
        ev.evaluate_texture(a[:10], a, np.ones(a.shape[:2], bool))
    with pytest.raises(InputError, match="bool mask"):
        ev.evaluate_texture(a, a, np.ones(a.shape[:2]))
    with pytest.raises(InputError, match="no finite texel"):
        ev.evaluate_texture(a, a, np.zeros(a.shape[:2], bool))


# ----------------------------------------------------------------------------- heat map
def test_heatmap_written(tmp_path, head):
    err = np.abs(head.vertices[:, 0]) * 40.0          # 0..3 mm across the face
    err[:100] = np.nan
    out = ev.error_heatmap(head, err, tmp_path / "sub" / "heat.png")
    img = cv2.imread(str(out))
    assert out.stat().st_size > 1000 and img.shape == (512, 2 * 512 + 110, 3)
    assert (img[:, :1024] != 255).any(axis=2).mean() > 0.1       # the head is drawn
    assert sorted(p.name for p in out.parent.iterdir()) == ["heat.png"]   # no temp left
    pts = ev.error_heatmap(head.vertices[::5], err[::5], tmp_path / "pts.png", views=("side",))
    assert cv2.imread(str(pts)).shape == (512, 512 + 110, 3)
    with pytest.raises(InputError, match="unknown view"):
        ev.error_heatmap(head, err, tmp_path / "x.png", views=("top",))


# ----------------------------------------------------------------------------- files / CLI
def _write_exr(path, img):
    import OpenEXR

    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    with OpenEXR.File(header, {"RGB": np.ascontiguousarray(img, np.float32)}) as f:
        f.write(str(path))


def _truth_dir(tmp_path, head):
    d = tmp_path / "truth"
    d.mkdir()
    trimesh.Trimesh(head.vertices, head.faces, process=False).export(d / "mesh.ply")
    lm_idx = np.arange(0, head.n_vertices, head.n_vertices // 10)
    (d / "landmarks_3d.json").write_text(json.dumps(head.vertices[lm_idx].tolist()))
    lab, _ = _head_labels(head)
    np.save(d / "vertex_regions.npy", lab.astype(np.int16))
    _write_exr(d / "albedo.exr", _albedo())
    return d, lm_idx


def test_evaluate_cli_round_trip(tmp_path, head):
    truth, lm_idx = _truth_dir(tmp_path, head)
    rng = np.random.default_rng(6)
    R, t = _random_rotation(rng), np.array([0.1, 0.0, -0.05])
    moved = head.vertices.astype(np.float64) @ R.T + t
    trimesh.Trimesh(moved, head.faces, process=False).export(tmp_path / "pred.obj")
    (tmp_path / "pred_lm.json").write_text(json.dumps(moved[lm_idx].tolist()))
    _write_exr(tmp_path / "pred_albedo.exr", 2 * _albedo())
    res = ev.evaluate_cli(tmp_path / "pred.obj", truth, tmp_path / "pred_albedo.exr",
                          pred_landmarks=tmp_path / "pred_lm.json",
                          heatmap_png=tmp_path / "heat.png")
    json.dumps(res, allow_nan=False)
    g = res["geometry"]
    assert g["median_mm"] < 0.01 and set(g["regions"]) == set(ev.EVAL_REGIONS)
    assert res["texture"]["delta_e2000_mean"] < 1e-3
    assert (tmp_path / "heat.png").stat().st_size > 1000


def test_evaluate_cli_bad_input(tmp_path, head):
    truth, _ = _truth_dir(tmp_path, head)
    trimesh.Trimesh(head.vertices, head.faces, process=False).export(tmp_path / "pred.ply")
    (tmp_path / "empty.ply").write_text("ply\nformat ascii 1.0\nelement vertex 0\n"
                                        "element face 0\nproperty list uchar int vertex_indices\n"
                                        "end_header\n")
    with pytest.raises(InputError, match="empty.ply"):
        ev.evaluate_cli(tmp_path / "empty.ply", truth)
    with pytest.raises(InputError, match="missing.ply: mesh file not found"):
        ev.evaluate_cli(tmp_path / "missing.ply", truth)
    with pytest.raises(InputError, match="albedo.exr: required truth file is missing"):
        (truth / "albedo.exr").unlink()
        ev.evaluate_cli(tmp_path / "pred.ply", truth, pred_albedo=tmp_path / "x.exr")
    (truth / "landmarks_3d.json").unlink()
    with pytest.raises(InputError, match="landmarks_3d.json: required truth file is missing"):
        ev.evaluate_cli(tmp_path / "pred.ply", truth)
    with pytest.raises(InputError, match="truth folder not found"):
        ev.evaluate_cli(tmp_path / "pred.ply", tmp_path / "nope")


def test_run_errors_head_aligned_undo_a_head_frame_offset(tmp_path):
    """A run whose fitted head sits in another frame than the truth head (rigid offset G) and
    whose camera is exact relative to its own head: the raw pose errors see G, the head-aligned
    ones (evaluate.head_gauge: fitted face → truth face, geometry only) are ~0."""
    from mitsuface.camera import Camera
    from mitsuface.synth import write_mesh_files
    from mitsuface.template import load_template
    t = load_template("makehuman")
    R0 = ev._rodrigues(np.radians([1.5, -2.0, 0.7]))
    t0 = np.array([0.004, -0.006, 0.003])                     # metres
    v = t.mesh.vertices.astype(np.float64)
    truth, run = tmp_path / "truth", tmp_path / "run"
    (truth).mkdir()
    (run / "poses").mkdir(parents=True)
    write_mesh_files(t.mesh.with_vertices((v @ R0.T + t0).astype(np.float32)), truth)
    tc = Camera.orbit(30.0, 5.0, 0.5, target=(0.0, 0.0, 0.03))
    (truth / "views.json").write_text(json.dumps({"left30": {"camera": json.loads(tc.to_json()),
                                                             "head_yaw_deg": -30.0}}))
    # x = R_c X_truth + t_c with X_truth = R0 X_fit + t0: the exact camera of the fitted frame
    est = Camera(tc.K, tc.width, tc.height, tc.R @ R0, tc.t + tc.R @ t0)
    (run / "poses" / "left30.json").write_text(est.to_json())
    (run / "identity.json").write_text(json.dumps({"identity": [0.0] * len(t.identity_names)}))
    (run / "summary.json").write_text(json.dumps({"template": "makehuman"}))
    r = ev.evaluate_run(run, truth)
    g, rec = r["head_gauge"], r["views"]["left30"]
    assert abs(g["rotation_deg"] - np.degrees(np.linalg.norm(np.radians([1.5, -2.0, 0.7])))) < 0.01
    assert abs(g["translation_mm"] - np.linalg.norm(t0) * 1e3) < 0.05
    assert rec["rotation_error_deg"] > 2.0 and rec["position_error_mm"] > 10.0
    assert rec["rotation_error_deg_head_aligned"] < 0.01
    assert rec["position_error_mm_head_aligned"] < 0.05
    assert rec["translation_error_mm_head_aligned"] < 0.05
    # no fitted head → no head-aligned keys (and no crash)
    (run / "identity.json").unlink()
    assert "rotation_error_deg_head_aligned" not in ev.evaluate_run(run, truth)["views"]["left30"]


def test_run_segmentation_of_another_size_is_a_clear_input_error(tmp_path):
    """A run evaluated against the truth of another capture size (512-px run, 1024-px truth)
    names the file and the two shapes instead of a numpy broadcasting traceback."""
    import cv2
    from mitsuface.camera import Camera
    from mitsuface.synth import write_mesh_files
    from mitsuface.template import load_template
    t = load_template("makehuman")
    truth, run = tmp_path / "truth", tmp_path / "run"
    truth.mkdir()
    (run / "poses").mkdir(parents=True)
    (run / "segmentation").mkdir()
    write_mesh_files(t.mesh, truth)
    tc = Camera.orbit(0.0, 0.0, 0.5, target=(0.0, 0.0, 0.03))
    (truth / "views.json").write_text(json.dumps({"front": {"camera": json.loads(tc.to_json()),
                                                            "head_yaw_deg": 0.0}}))
    (run / "poses" / "front.json").write_text(tc.to_json())
    (truth / "labels.json").write_text(json.dumps({"0": "skin", "1": "background"}))
    cv2.imwrite(str(truth / "labels_front.png"), np.zeros((64, 64), np.uint8))
    cv2.imwrite(str(run / "segmentation" / "front_photo.png"), np.zeros((32, 32), np.uint8))
    with pytest.raises(InputError, match=r"front_photo.png: segmentation \(32, 32\) does not "
                                         r"match the truth label map .*labels_front.png \(64, 64\)"):
        ev.evaluate_run(run, truth)


def test_refine_run_cameras_are_measured_relative_to_the_refined_head(tmp_path):
    """A refine run whose refined head (refine_1/mesh.ply) sits in another frame than the truth
    head (rigid offset G) and whose final camera is exact relative to that head: evaluate_run
    reports the alignment from RUN/align and, under "refined", raw errors that see G and
    head-aligned ones (evaluate.mesh_gauge of the refined mesh) that are ~0; refine_0 is not
    taken once refine_1 has finished, and a run with no finished refinement is an InputError."""
    from mitsuface.camera import Camera
    from mitsuface.synth import write_mesh_files
    from mitsuface.template import load_template
    t = load_template("makehuman")
    rv = np.radians([-1.0, 2.5, 0.4])
    R0, t0 = ev._rodrigues(rv), np.array([-0.003, 0.005, 0.002])
    v = t.mesh.vertices.astype(np.float64)
    truth, run = tmp_path / "truth", tmp_path / "run"
    truth.mkdir()
    write_mesh_files(t.mesh.with_vertices((v @ R0.T + t0).astype(np.float32)), truth)
    tc = Camera.orbit(-45.0, 3.0, 0.45, target=(0.0, 0.0, 0.03))
    (truth / "views.json").write_text(json.dumps({"left45": {"camera": json.loads(tc.to_json()),
                                                             "head_yaw_deg": 45.0}}))
    (run / "align" / "poses").mkdir(parents=True)
    (run / "align" / "poses" / "left45.json").write_text(tc.to_json())
    exact = Camera(tc.K, tc.width, tc.height, tc.R @ R0, tc.t + tc.R @ t0)
    for k, cam in ((0, tc), (1, exact)):
        (run / f"refine_{k}" / "cameras").mkdir(parents=True)
        write_mesh_files(t.mesh, run / f"refine_{k}")
        (run / f"refine_{k}" / "cameras" / "left45.json").write_text(cam.to_json())
    (run / "stages.json").write_text(json.dumps({"finished": ["align", "refine_0"]}))
    r0 = ev.evaluate_run(run, truth)["refined"]
    assert r0["outer"] == 0
    (run / "stages.json").write_text(json.dumps({"finished": ["align", "refine_0", "refine_1"]}))
    r = ev.evaluate_run(run, truth)
    assert r["views"]["left45"]["rotation_error_deg"] < 1e-6          # the alignment: tc itself
    ref = r["refined"]
    assert ref["outer"] == 1
    assert abs(ref["head_gauge"]["rotation_deg"] - np.degrees(np.linalg.norm(rv))) < 0.01
    rec = ref["views"]["left45"]
    assert rec["rotation_error_deg"] > 2.0 and rec["position_error_mm"] > 10.0
    assert rec["rotation_error_deg_head_aligned"] < 0.01
    assert rec["position_error_mm_head_aligned"] < 0.05
    assert ref["median"]["translation_error_mm_head_aligned"] < 0.05
    res = subprocess.run([sys.executable, "-m", "mitsuface", "evaluate", "--run", str(run),
                          "--truth", str(truth)], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    assert (f"refined left45 (refine_1): rotation {rec['rotation_error_deg']:.2f} deg, camera centre "
            f"{rec['position_error_mm']:.1f} mm; relative to the refined head 0.00 deg") in res.stdout
    (run / "stages.json").write_text(json.dumps({"finished": ["align"]}))
    assert "refined" not in ev.evaluate_run(run / "align", truth)
    with pytest.raises(InputError, match="not an alignment run"):
        ev.evaluate_run(run, truth)
    with pytest.raises(InputError, match="no finished refine_k stage"):
        ev.evaluate_refined_cameras(run, truth)


def test_scan_aligned_camera_frame_is_blind_to_vertices_sliding_along_the_surface(tmp_path):
    """A refined head with the truth's exact surface (in another frame, rigid G) whose vertices
    slid along it (turned 1.5° about the vertical axis, then put back on the surface) and exact
    cameras relative to that surface: the vertex-to-vertex gauge (Umeyama) reads the slide as a
    turn of the head and charges it to every camera, the scan-to-mesh frame (ICP of the surface)
    does not; common_rotation puts that error in the shared turn, none in the residuals."""
    from mitsuface.camera import Camera
    from mitsuface.synth import write_mesh_files
    from mitsuface.template import load_template
    t = load_template("makehuman")
    v = t.mesh.vertices.astype(np.float64)
    f = np.asarray(t.mesh.faces)
    rv = np.radians([0.8, -1.2, 0.3])
    R0, t0 = ev._rodrigues(rv), np.array([0.004, -0.002, 0.003])
    truth, run = tmp_path / "truth", tmp_path / "run"
    truth.mkdir()
    write_mesh_files(t.mesh.with_vertices((v @ R0.T + t0).astype(np.float32)), truth)
    c = v.mean(0)
    turned = (v - c) @ ev._rodrigues(np.radians([0.0, 1.5, 0.0])).T + c
    slid = ev.SurfaceIndex(v, f).closest(turned)[0]
    cams = {"front": Camera.orbit(0.0, 2.0, 0.5, target=(0.0, 0.0, 0.03)),
            "left45": Camera.orbit(-45.0, 3.0, 0.5, target=(0.0, 0.0, 0.03))}
    (truth / "views.json").write_text(json.dumps({k: {"camera": json.loads(c.to_json()), "head_yaw_deg": 0.0}
                                                  for k, c in cams.items()}))
    (run / "align" / "poses").mkdir(parents=True)
    (run / "refine_0" / "cameras").mkdir(parents=True)
    write_mesh_files(t.mesh.with_vertices(slid.astype(np.float32)), run / "refine_0")
    for k, tc in cams.items():
        (run / "align" / "poses" / f"{k}.json").write_text(tc.to_json())
        exact = Camera(tc.K, tc.width, tc.height, tc.R @ R0, tc.t + tc.R @ t0)
        (run / "refine_0" / "cameras" / f"{k}.json").write_text(exact.to_json())
    (run / "stages.json").write_text(json.dumps({"finished": ["align", "refine_0"]}))
    ref = ev.evaluate_refined_cameras(run, truth)
    assert ref["head_gauge"]["scan"]["from_umeyama_deg"] > 0.5
    for k in cams:
        rec = ref["views"][k]
        assert rec["rotation_error_deg_head_aligned"] > 0.5
        assert rec["rotation_error_deg_scan_aligned"] < 0.1
        assert rec["position_error_mm_scan_aligned"] < 1.0 < rec["position_error_mm_head_aligned"]
    cr = ref["common_rotation"]
    assert cr["head_aligned"]["common_deg"] > 0.5 and cr["scan_aligned"]["common_deg"] < 0.1
    assert max(cr["head_aligned"]["residual_deg"].values()) < 0.05
    res = subprocess.run([sys.executable, "-m", "mitsuface", "evaluate", "--run", str(run),
                          "--truth", str(truth)], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    rec = ref["views"]["front"]
    assert (f"; in the scan-to-mesh frame {rec['rotation_error_deg_scan_aligned']:.2f} deg, "
            f"{rec['translation_error_mm_scan_aligned']:.1f} mm, "
            f"{rec['position_error_mm_scan_aligned']:.1f} mm") in res.stdout


# ----------------------------------------------------------------------------- visible surface
def _head_with_hidden_part(head):
    """``head`` plus a dense closed sphere inside it (a stand-in for the teeth and tongue that
    the truth mesh holds and no photo sees), centred 40 mm behind the nose tip."""
    inner = trimesh.creation.icosphere(subdivisions=5, radius=0.015)
    nose = head.vertices[np.argmax(head.vertices[:, 2])].astype(np.float64)
    iv = inner.vertices + nose - [0.0, 0.0, 0.04]
    v = np.concatenate([head.vertices.astype(np.float64), iv])
    f = np.concatenate([head.faces, inner.faces + head.n_vertices])
    return _mesh(v, f), np.arange(head.n_vertices, len(v))


def test_visible_vertices_sees_neither_the_inside_nor_the_back(head):
    from mitsuface.camera import Camera
    truth, inner = _head_with_hidden_part(head)
    v = truth.vertices.astype(np.float64)
    front = Camera.orbit(0, 0, 0.6, fov_deg=30, width=256, height=256)
    seen = ev.visible_vertices(truth, [front])
    assert not seen[inner].any()                              # inside the head: never seen
    outer = np.arange(head.n_vertices)
    facing = outer[v[outer, 2] > 0.05]                        # the face, turned to the camera
    back = outer[v[outer, 2] < -0.02]
    assert seen[facing].mean() > 0.98 and not seen[back].any()
    # a camera behind the head sees the back, still not the inside
    both = ev.visible_vertices(truth, [front, Camera.orbit(180, 0, 0.6, fov_deg=30, width=256,
                                                           height=256)])
    assert both[back].mean() > 0.98 and not both[inner].any()


def test_visible_protocol_measures_only_what_a_camera_sees(tmp_path, head):
    """A prediction wrong only inside the head (the hidden part 3 mm off) is wrong under the
    all-vertex protocol and exact under the visible one; one 1 mm too far out on the whole face
    shows in both. evaluate_cli reports the visible one when the truth has its cameras."""
    from mitsuface.camera import Camera
    truth, inner = _head_with_hidden_part(head)
    cams = [Camera.orbit(y, 0, 0.6, fov_deg=30, width=256, height=256) for y in (-90, -45, 0, 45, 90)]
    seen = ev.visible_vertices(truth, cams)
    v = truth.vertices.astype(np.float64)
    crop = ev.face_crop(v, v[np.argmax(v[:, 2])], ev.CROP_RADIUS)
    frac_inner = np.isin(np.flatnonzero(crop), inner).mean()
    assert frac_inner > 0.5                                   # the hidden part dominates the crop
    moved = v.copy()
    moved[inner] += [0.0, 0.0, 0.003]
    pred_inner = _mesh(moved, truth.faces)
    a = ev.evaluate_geometry(pred_inner, truth, icp_iters=0)
    b = ev.evaluate_geometry(pred_inner, truth, icp_iters=0, visible=seen)
    assert a["median_mm"] > 1.0 and b["median_mm"] < 1e-3
    outer = np.arange(head.n_vertices)
    n = trimesh.Trimesh(v, truth.faces, process=False).vertex_normals
    out = v.copy()
    out[outer] += 0.001 * n[outer]
    c = ev.evaluate_geometry(_mesh(out, truth.faces), truth, icp_iters=0, visible=seen)
    assert abs(c["median_mm"] - 1.0) < 0.05
    # through evaluate_cli: the truth folder with views.json gets "geometry_visible"
    d = tmp_path / "truth"
    d.mkdir()
    trimesh.Trimesh(v, truth.faces, process=False).export(d / "mesh.ply")
    lm = np.arange(0, head.n_vertices, head.n_vertices // 10)
    (d / "landmarks_3d.json").write_text(json.dumps(v[lm].tolist()))
    trimesh.Trimesh(moved, truth.faces, process=False).export(tmp_path / "pred.ply")
    (tmp_path / "lm.json").write_text(json.dumps(moved[lm].tolist()))
    res = ev.evaluate_cli(tmp_path / "pred.ply", d, pred_landmarks=tmp_path / "lm.json")
    assert "geometry_visible" not in res                      # no truth cameras, no visible protocol
    (d / "views.json").write_text(json.dumps({f"v{i}": {"camera": c.to_json()}
                                              for i, c in enumerate(cams)}))
    res = ev.evaluate_cli(tmp_path / "pred.ply", d, pred_landmarks=tmp_path / "lm.json")
    gv = res["geometry_visible"]
    assert gv["median_mm"] < 0.01 and gv["regions"] == {}
    assert gv["n"] == int((crop & seen).sum()) < res["geometry"]["n"]
    assert abs(gv["visible_fraction_of_crop"] - seen[crop].mean()) <= 5e-5
    (d / "views.json").write_text("{not json")
    with pytest.raises(InputError, match="views.json: cannot read the truth cameras"):
        ev.evaluate_cli(tmp_path / "pred.ply", d, pred_landmarks=tmp_path / "lm.json")
