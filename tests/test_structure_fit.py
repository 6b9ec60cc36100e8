"""mitsuface.structure_fit: the displacements D that move a head onto triangulated points, the
inner parts carried with the skin, and the evaluation measuring cameras relative to head.ply."""
import json

import numpy as np

from meshes_for_tests import uv_sphere
from mitsuface import evaluate as ev
from mitsuface.structure_fit import carry_inner, fit_displacements


def _target_points(n_lat=60, n_lon=80):
    """Points of a bumped, shifted sphere (front half only, as a camera rig sees a face)."""
    s = uv_sphere(n_lat, n_lon, radius=0.1)
    u = s.vertices / np.linalg.norm(s.vertices, axis=1, keepdims=True)
    r = 0.1 + 0.004 * np.clip(u[:, 2], 0, None) ** 2          # a 4 mm bump towards +z
    p = u * r[:, None] + np.array([0.002, -0.001, 0.0])
    return p[u[:, 2] > 0.1]


def test_fit_displacements_moves_the_surface_onto_the_points():
    """The sphere's front is moved onto points 1-6 mm off it (median distance down by more than
    10×); the unseen back follows smoothly (no vertex moves further than the largest offset)."""
    s = uv_sphere(30, 40, radius=0.1)
    Y = _target_points()
    before = ev.SurfaceIndex(s.vertices, s.faces).closest(Y)[1]
    D, log = fit_displacements(s.vertices, s.faces, Y)
    after = ev.SurfaceIndex(s.vertices + D, s.faces).closest(Y)[1]
    assert np.median(before) > 1e-3
    assert np.median(after) < 0.1 * np.median(before), (np.median(before), np.median(after))
    assert np.linalg.norm(D, axis=1).max() < 0.0065
    assert log[0]["median_mm"] > log[-1]["median_mm"]


def test_carry_inner_gives_inner_vertices_the_nearby_outer_displacement():
    rng = np.random.default_rng(1)
    X = rng.uniform(-0.05, 0.05, (400, 3))
    inner = np.zeros(400, bool)
    inner[:50] = True
    D = np.zeros((400, 3))
    D[~inner] = [0.001, -0.002, 0.0005]
    D[inner] = 0.05                                            # whatever the fit left there
    out = carry_inner(X, D, inner)
    assert np.allclose(out[inner], [0.001, -0.002, 0.0005])
    assert np.array_equal(out[~inner], D[~inner])


def test_run_errors_are_relative_to_head_ply_when_the_run_has_one(tmp_path):
    """A run whose identity head is the truth but whose head.ply sits rigidly moved by G, with a
    camera exact relative to head.ply: the head-aligned errors (evaluate.head_gauge "auto") are
    ~0, the gauge names head.ply, and "identity_head" (the cameras relative to the identity head)
    shows G."""
    from mitsuface.camera import Camera
    from mitsuface.synth import write_mesh_files
    from mitsuface.template import load_template
    t = load_template("makehuman")
    R0 = ev._rodrigues(np.radians([1.0, 1.5, -0.5]))
    t0 = np.array([-0.003, 0.004, 0.002])
    v = t.mesh.vertices.astype(np.float64)
    truth, run = tmp_path / "truth", tmp_path / "run"
    truth.mkdir()
    (run / "poses").mkdir(parents=True)
    write_mesh_files(t.mesh, truth)
    # head.ply = G⁻¹(template): X_truth = R0 X_head + t0
    write_mesh_files(t.mesh.with_vertices(((v - t0) @ R0).astype(np.float32)), run, "head")
    tc = Camera.orbit(45.0, 0.0, 0.5, target=(0.0, 0.0, 0.03))
    (truth / "views.json").write_text(json.dumps({"left45": {"camera": json.loads(tc.to_json()),
                                                             "head_yaw_deg": -45.0}}))
    est = Camera(tc.K, tc.width, tc.height, tc.R @ R0, tc.t + tc.R @ t0)
    (run / "poses" / "left45.json").write_text(est.to_json())
    (run / "identity.json").write_text(json.dumps({"identity": [0.0] * len(t.identity_names)}))
    (run / "summary.json").write_text(json.dumps({"template": "makehuman"}))
    r = ev.evaluate_run(run, truth)
    rec = r["views"]["left45"]
    assert r["head_gauge"]["head"] == "head.ply"
    assert rec["rotation_error_deg_head_aligned"] < 0.01 and rec["position_error_mm_head_aligned"] < 0.05
    assert rec["position_error_mm_scan_aligned"] < 0.1
    ih = r["identity_head"]["views"]["left45"]
    assert ih["rotation_error_deg_head_aligned"] > 1.5 and ih["position_error_mm_head_aligned"] > 5.0
    (run / "head.ply").unlink()                                # no head.ply: the identity head
    r2 = ev.evaluate_run(run, truth)
    assert r2["head_gauge"]["head"] == "identity" and "identity_head" not in r2


def test_finish_head_leaves_no_flipped_triangle_or_new_intersection(tmp_path):
    """A displacement that pushes the most frontal skin vertex 10 mm in, through its
    neighbours (its fan flips): head.ply (finish_head) has no flipped triangle and no
    self-intersecting pair the identity head did not have, and head_fit.json says so."""
    from mitsuface.evaluate import load_mesh_file
    from mitsuface.mesh_validity import validity_report
    from mitsuface.structure_fit import finish_head
    from mitsuface.template import load_template
    t = load_template("makehuman")
    head = t.mesh
    X = head.vertices.astype(np.float64)
    D = np.zeros_like(X)
    reg = np.full(len(X), -1)
    for f, r in zip(head.faces, t.region):
        reg[f] = r
    skin = np.nonzero(reg == t.region_names.index("skin"))[0]
    v = skin[np.argmax(X[skin, 2])]                      # the most frontal skin vertex
    D[v] = -0.01 * np.array([0.0, 0.0, 1.0])             # pushed 10 mm in: its fan flips
    before = validity_report(head.with_vertices((X + D).astype(np.float32)), head)
    assert before["flipped_triangles"] > 0
    info = finish_head(tmp_path, t, head, D, {"points": 0, "iterations": [], "seconds": {}})
    out = load_mesh_file(tmp_path / "head.ply")
    after = validity_report(head.with_vertices(out.vertices.astype(np.float32)), head)
    assert after["flipped_triangles"] == 0 and after["new_self_intersecting_pairs"] == 0
    assert info["repair"]["flipped_after"] == 0 and info["repair"]["new_pairs_after"] == 0
    assert np.allclose(np.load(tmp_path / "head_displacement.npy"), out.vertices - X, atol=1e-6)
