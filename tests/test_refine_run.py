"""`mitsuface refine` end to end on a tiny synthetic subject (192 px photos, refined at 96 px).

Checks the run folder (meshes with UVs, renders, log with losses per iteration, validity counts),
that --resume recomputes nothing of a finished run, that a run stopped after a stage resumes from
there without touching the finished stages, the one-line errors for bad configs and a non-empty
--out, and the validity counters on meshes with a known flipped / intersecting triangle.
"""
import json
import subprocess
import sys

import cv2
import numpy as np
import pytest

from mitsuface.mesh_validity import flipped_triangles, self_intersecting_pairs, validity_report
from mitsuface.refine_run import RefineConfig, load_config, refine_capture
from mitsuface.synth import synthesize
from mitsuface.types import Mesh

TINY = dict(outer=2, iters=2, size=96, spp=2, texture_size=128, views=("front", "left45"),
            render_spp=2, realign_iters=0)
TOML = """[run]
outer = 2
iters = 2
size = 96
spp = 2
texture_size = 128
views = ["front", "left45"]
render_spp = 2
[align]
realign_iters = 0
"""


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "mitsuface", *map(str, args)],
                          capture_output=True, text=True, timeout=300)


def _one_line_error(p, *words):
    lines = p.stderr.strip().splitlines()
    assert p.returncode == 2, (p.returncode, p.stderr[-2000:])
    assert len(lines) == 1 and lines[0].startswith("mitsuface: error: "), p.stderr[-2000:]
    for w in words:
        assert w in lines[0], (w, lines[0])


def _mtimes(folder):
    return {p: p.stat().st_mtime_ns for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    root = tmp_path_factory.mktemp("refine_run")
    subj = root / "subject"
    synthesize(4, subj, size=192, spp=4, views=("front", "left45"), progress=False)
    out = root / "run"
    summary = refine_capture(subj, out, RefineConfig(**TINY), progress=False)
    return subj, out, summary


def test_run_writes_meshes_renders_and_log(run):
    subj, out, summary = run
    from mitsuface.evaluate import load_mesh_file
    stages = json.loads((out / "stages.json").read_text())
    assert stages["finished"] == ["align", "start", "prepare_0", "refine_0", "prepare_1",
                                  "refine_1", "report"]
    assert not list(out.glob(".partial-*"))
    start = load_mesh_file(out / "start" / "mesh.ply")
    for k, views in ((0, ["front"]), (1, ["front", "left45"])):   # §4.4: front first, then all
        d = out / f"refine_{k}"
        m = load_mesh_file(d / "mesh.ply")
        assert m.n_vertices == start.n_vertices and np.array_equal(m.faces, start.faces)
        assert np.isfinite(m.vertices).all()
        obj = (d / "mesh.obj").read_text()
        assert obj.count("\nvt ") > 1000 and "/" in obj.split("\nf ", 1)[1].split("\n", 1)[0]
        for v in views:
            img = cv2.imread(str(d / "renders" / f"{v}.png"))
            assert img is not None and img.shape == (96, 4 * 96, 3) and img.std() > 5
        h = json.loads((d / "history.json").read_text())
        assert h["views"] == views and len(h["history"]["L_photo"]) == 2
        assert all(np.isfinite(h["history"][n]).all() for n in ("L_photo", "L_edge", "E"))
        # resolve_intersections ran on v^{k+1}; the validity counted is that of the repaired mesh
        rep = h["repair"]
        assert rep is not None and rep["new_pairs_after"] == 0 and rep["flipped_after"] == 0
        assert rep["new_pairs_before"] >= rep["new_pairs_after"]
        assert h["validity"]["new_self_intersecting_pairs"] == 0
        assert h["validity"]["flipped_triangles"] == 0
    # the head moved (refinement happened) but stayed within a few mm
    v0, v1 = np.load(out / "start/vertices.npy"), np.load(out / "refine_1/vertices.npy")
    assert 1e-6 < np.abs(v1 - v0).max() < 5e-3
    log = json.loads((out / "log.json").read_text())
    assert [o["views"] for o in log["outer"]] == [["front"], ["front", "left45"]]
    assert len(log["outer"][1]["losses"]["L_sem"]) == 2 and log["outer"][1]["losses"]["L_sem"][0] > 0
    assert log["peak_rss_mib"] > 100 and log["s_per_iter_median"] > 0
    for key in ("flipped_triangles", "self_intersecting_pairs", "new_self_intersecting_pairs"):
        assert isinstance(log["validity"][key], int) and log["validity"][key] >= 0
    assert summary["validity"] == log["validity"]
    assert (out / "prepare_1" / "left45_texture.exr").is_file()
    assert (out / "prepare_1" / "left45_flow.npy").is_file()


def test_resume_of_a_finished_run_recomputes_nothing(run):
    subj, out, _ = run
    before = _mtimes(out)
    p = _cli("refine", subj, "--out", out, "--config", _toml(out.parent), "--resume")
    assert p.returncode == 0, p.stderr[-2000:]
    assert _mtimes(out) == before


def _toml(folder):
    path = folder / "tiny.toml"
    path.write_text(TOML)
    return path


def test_stopped_run_resumes_from_the_last_finished_stage(run, tmp_path):
    subj, full, _ = run
    out = tmp_path / "run"
    cfg = load_config(_toml(tmp_path), outer=1)
    r = refine_capture(subj, out, cfg, progress=False, align_run=full / "align",
                       stop_after="prepare_0")
    assert r == {"stopped_after": "prepare_0"}
    assert json.loads((out / "stages.json").read_text())["finished"] == ["align", "start", "prepare_0"]
    (out / ".partial-refine_0").mkdir()                # what a killed refine stage leaves behind
    (out / ".partial-refine_0" / "mesh.ply").write_bytes(b"half")
    done = _mtimes(out / "prepare_0") | _mtimes(out / "start")
    with pytest.raises(Exception, match="--resume"):    # never continued without --resume
        refine_capture(subj, out, cfg, progress=False)
    refine_capture(subj, out, cfg, resume=True, progress=False)
    assert (_mtimes(out / "prepare_0") | _mtimes(out / "start")) == done
    assert json.loads((out / "stages.json").read_text())["finished"][-2:] == ["refine_0", "report"]
    assert not (out / ".partial-refine_0").exists()
    assert (out / "refine_0" / "mesh.ply").stat().st_size > 1000


@pytest.mark.parametrize("text, words", [
    ("[run]\nouter = 2\nbogus = 1\n", ["bad.toml", "run.bogus"]),
    ("[weights]\nL_fancy = 1.0\n", ["bad.toml", "weights.L_fancy"]),
    ("[speed]\nfast = true\n", ["bad.toml", "[speed]"]),
    ("[run]\nouter = 'two'\n", ["bad.toml", "run.outer"]),
    ("[run]\nouter = 0\n", ["bad.toml", "outer"]),
    ("[weights]\nL_edge = -1.0\n", ["bad.toml", "L_edge"]),
    ("[run\nouter = 2\n", ["bad.toml", "TOML"]),
    ("[run]\nsem_exclude = \"ears\"\n", ["bad.toml", "run.sem_exclude"]),
    ("[run]\nsem_exclude = [\"antlers\"]\n", ["sem_exclude", "antlers"]),
    ("[run]\nxview_exclude = \"ears\"\n", ["bad.toml", "run.xview_exclude"]),
    ("[run]\nxview_exclude = [\"antlers\"]\n", ["xview_exclude", "antlers"]),
    ("[weights]\ncamera_lr = -0.02\n", ["bad.toml", "camera_lr", ">= 0"]),
    ("[weights]\ncamera_lr = \"fast\"\n", ["bad.toml", "camera_lr", "wrong type"]),
    ("[weights]\ncamera_prior = nan\n", ["bad.toml", "camera_prior", "finite"]),
    ("[run]\nregularize_to = \"template\"\n", ["bad.toml", "regularize_to", "start"]),
    ("[run]\nxview_pairs = [\"front->back\"]\n", ["bad.toml", "xview_pairs", "front->back"]),
    ("[weights]\nxview = -0.01\n", ["bad.toml", "xview", ">= 0"]),
    ("[run]\nsem_edges = 1\n", ["bad.toml", "run.sem_edges"]),
    ("[run]\nsem_edges = \"nose\"\n", ["bad.toml", "sem_edges", "contour"]),
    ("[run]\nxview_flow = \"coarse\"\n", ["bad.toml", "xview_flow", "fine"]),
    ("[run]\nxview_mask = \"photo\"\n", ["bad.toml", "xview_mask", "both"]),
    ("[run]\nsem_flow = \"tangent\"\n", ["bad.toml", "sem_flow", "normal"]),
    ("[run]\nsem_flow = \"normal\"\nsem_edges = \"all\"\n", ["bad.toml", "sem_flow", "sem_edges"]),
    ("[run]\nsem_flow = \"distance\"\nsem_edges = \"no_label\"\n", ["bad.toml", "sem_flow", "sem_edges"]),
    ("[run]\nxview_regauge = \"rotation\"\n", ["bad.toml", "xview_regauge", "auto"]),
    ("[weights]\nlr_final = 0.0\n", ["bad.toml", "lr_final", "(0, 1]"]),
    ("[run]\nxview_bundle_size = 8\n", ["bad.toml", "xview_bundle_size", ">= 32"]),
    ("[run]\nxview_bundle_rounds = 0\n", ["bad.toml", "xview_bundle_rounds", ">= 1"]),
    ("[run]\nxview_size = 2048\nxview_pnp = true\n", ["bad.toml", "xview_size", "xview_pnp"]),
    ("[run]\nstiff_regions = [\"antlers\"]\n", ["stiff_regions", "antlers"]),
    ("[run]\nstiff_factor = 0.0\n", ["bad.toml", "stiff_factor", "> 0"]),
    ("[run]\nouter = 2\nsem_outer = [2]\n", ["bad.toml", "sem_outer", "0..1"]),
    ("[run]\nstart = \"scan\"\n", ["bad.toml", "start", "structure"]),
])
def test_bad_config_is_one_line_exit_2(tmp_path, text, words):
    cfg = tmp_path / "bad.toml"
    cfg.write_text(text)
    p = _cli("refine", tmp_path, "--out", tmp_path / "out", "--config", cfg)
    _one_line_error(p, *words)
    assert not (tmp_path / "out").exists()


def test_stiff_weight_marks_the_region_vertices():
    """[run] stiff_regions: ω = stiff_factor on every vertex of an ear face, 1 on the vertices of
    no ear face; None without stiff regions."""
    from mitsuface.refine_run import stiff_weight
    from mitsuface.template import load_template
    t = load_template("makehuman")
    assert stiff_weight(t, RefineConfig()) is None
    w = stiff_weight(t, RefineConfig(stiff_regions=("ears",), stiff_factor=7.0))
    ear = np.zeros(t.mesh.n_vertices, bool)
    ear[t.mesh.faces[t.region == t.region_id("ears")].ravel()] = True
    assert w.shape == (t.mesh.n_vertices,) and ear.sum() > 100
    assert np.all(w[ear] == 7.0) and np.all(w[~ear] == 1.0)


def test_non_empty_out_and_missing_capture_are_refused(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    p = _cli("refine", tmp_path, "--out", out)
    _one_line_error(p, "--resume", str(out))
    p = _cli("refine", tmp_path, "--out", out, "--resume")
    _one_line_error(p, "not a refine run")
    assert (out / "notes.txt").read_text() == "mine" and len(list(out.iterdir())) == 1
    p = _cli("refine", tmp_path / "nope", "--out", tmp_path / "o2")
    _one_line_error(p, "nope")
    p = _cli("refine", tmp_path, "--out", tmp_path / "o3", "--outer", "0")
    _one_line_error(p, "--outer")


def _quad():
    """Two triangles of a unit square in z = 0, normals +z."""
    v = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], np.float32)
    f = np.array([[0, 1, 2], [0, 2, 3]], np.int32)
    return Mesh(v, f, np.zeros((1, 2), np.float32), np.zeros_like(f))


def test_flipped_triangle_counter():
    m0 = _quad()
    v = m0.vertices.copy()
    v[3] = [1.5, -0.5, 0.0]          # vertex 3 across edge 0–2: triangle 1 turns over
    flipped = flipped_triangles(m0.with_vertices(v), m0)
    assert flipped.tolist() == [1]
    v = m0.vertices.copy()
    v[3] = [0.2, 1.3, 0.1]           # moved but not flipped
    assert len(flipped_triangles(m0.with_vertices(v), m0)) == 0


def test_self_intersection_counter():
    # a triangle in z = 0 and one that pierces it vertically, sharing no vertex
    v = np.array([[0, 0, 0], [2, 0, 0], [0, 2, 0],
                  [0.5, 0.5, -1], [0.6, 0.5, 1], [0.5, 0.7, 1]], np.float32)
    f = np.array([[0, 1, 2], [3, 4, 5]], np.int32)
    m = Mesh(v, f, np.zeros((1, 2), np.float32), np.zeros_like(f))
    assert self_intersecting_pairs(m).tolist() == [[0, 1]]
    apart = m.with_vertices(v + np.array([[0, 0, 0]] * 3 + [[0, 0, 3]] * 3, np.float32))
    assert len(self_intersecting_pairs(apart)) == 0
    rep = validity_report(m, apart)
    assert rep["self_intersecting_pairs"] == 1 and rep["new_self_intersecting_pairs"] == 1
    assert rep["self_intersecting_pairs_start"] == 0
    # the two triangles share no vertex: two parts, so the pair is between parts, not within one
    assert rep["parts"] == 2 and rep["pairs_between_parts"] == 1
    assert rep["self_intersecting_pairs_within_parts"] == 0


def test_a_surface_crossing_itself_counts_within_its_part():
    # one connected strip: triangle 0 in z = 0, a bridge triangle 1 joined to it by vertex 2, and
    # triangle 2 joined to the bridge by vertex 4 that pierces triangle 0 vertically
    v = np.array([[0, 0, 0], [2, 0, 0], [0, 2, 0],        # 0 1 2: flat
                  [0, 3, 1],                              # 3: bridge
                  [0.5, 0.5, 1], [0.6, 0.5, -1], [0.5, 0.7, -1]], np.float32)
    f = np.array([[0, 1, 2], [2, 3, 4], [4, 5, 6]], np.int32)
    m = Mesh(v, f, np.zeros((1, 2), np.float32), np.zeros_like(f))
    pairs = self_intersecting_pairs(m)
    assert pairs.tolist() == [[0, 2]]
    flat = m.with_vertices(v * np.array([1, 1, 0], np.float32) + np.array([[0, 0, 0]] * 4 + [[0, 0, 5]] * 3, np.float32))
    rep = validity_report(m, flat)
    assert rep["parts"] == 1
    assert rep["self_intersecting_pairs_within_parts"] == 1 and rep["pairs_between_parts"] == 0
    assert rep["new_self_intersecting_pairs_within_parts"] == 1


def test_report_has_error_maps_and_numbers(run, tmp_path):
    from mitsuface.refine_run import refine_report
    subj, out, _ = run
    n = refine_report(out, subj, tmp_path / "report.html")
    html = (tmp_path / "report.html").read_text()
    assert [r["mesh"] for r in n["errors"]] == ["start", "outer 1"]
    for r in n["errors"]:
        assert 0 < r["median_mm"] < 20 and str(r["median_mm"]) in html
        # the visible-surface protocol's table (the subject's truth has its cameras)
        assert 0 < r["visible_median_mm"] < 20 and f"<td>{r['visible_median_mm']}</td>" in html
    assert "visible surface only" in html
    for name in ("report_error_before.png", "report_error_after.png", "report_render_front.png",
                 "report_render_left45.png"):
        img = cv2.imread(str(tmp_path / name))
        assert img is not None and img.std() > 5 and name in html
    assert json.loads((tmp_path / "report.json").read_text())["validity"] == n["validity"]
    # camera table: aligned and final cameras of both views, the numbers of evaluate --run
    from mitsuface.evaluate import evaluate_run
    ev = evaluate_run(out, subj / "truth")
    cams = {(r["cameras"], r["view"]): r for r in n["cameras"]}
    assert set(cams) == {(c, v) for c in ("aligned", "final") for v in ("front", "left45")}
    for v in ("front", "left45"):
        assert cams["final", v]["rotation_deg"] == round(ev["refined"]["views"][v]["rotation_error_deg"], 3)
        assert cams["aligned", v]["centre_mm"] == round(ev["views"][v]["position_error_mm"], 2)
        assert f"<td>{cams['final', v]['centre_mm_head']}</td>" in html


def test_camera_refinement_saves_the_cameras_and_the_next_outer_starts_from_them(run, tmp_path):
    """[weights] camera_lr > 0 (L_photo on, so the render path of the correction runs too): the
    front camera is the gauge and stays; the other view's refined camera is saved per outer
    iteration and is the camera prepare_1 uses (realign_iters = 0 keeps it as is; all views
    from outer 0 on)."""
    from mitsuface.camera import Camera
    subj, out, _ = run
    cfg = RefineConfig(**{**TINY, "iters": 4, "front_first": False}, weights={"camera_lr": 0.5, "sem": 0.01})
    refine_capture(subj, tmp_path / "cam", cfg, progress=False, align_run=out / "align")
    r = tmp_path / "cam"
    cam = lambda p: Camera.from_json(p.read_text())  # noqa: E731
    for k in (0, 1):
        f0, f1 = cam(r / f"prepare_{k}" / "front_camera.json"), cam(r / f"refine_{k}" / "cameras" / "front.json")
        assert np.array_equal(f0.R, f1.R) and np.array_equal(f0.t, f1.t)
        a, b = cam(r / f"prepare_{k}" / "left45_camera.json"), cam(r / f"refine_{k}" / "cameras" / "left45.json")
        assert (a.width, a.height) == (b.width, b.height) and np.array_equal(a.K, b.K)
        assert np.abs(a.t - b.t).max() > 1e-6 or np.abs(a.R - b.R).max() > 1e-7
        h = json.loads((r / f"refine_{k}" / "history.json").read_text())
        assert set(h["camera_correction"]) == {"left45"} and len(h["history"]["L_camera"]) == 4
        assert 0 < h["camera_correction"]["left45"]["rotation_deg"] < 5
    nxt = cam(r / "prepare_1" / "left45_camera.json")
    prev = cam(r / "refine_0" / "cameras" / "left45.json")
    assert np.allclose(nxt.R, prev.R, atol=1e-12) and np.allclose(nxt.t, prev.t, atol=1e-12)
    log = json.loads((r / "log.json").read_text())
    assert "left45" in log["outer"][1]["camera_correction"]
    # camera_lr = 0 (the fixture run): the saved cameras are the prepared ones
    for v in ("front", "left45"):
        a, b = cam(out / "prepare_1" / f"{v}_camera.json"), cam(out / "refine_1" / "cameras" / f"{v}.json")
        assert np.array_equal(a.R, b.R) and np.array_equal(a.t, b.t)


def test_shipped_configs_parse_and_the_default_is_the_builtin():
    from pathlib import Path
    from mitsuface.refine_run import weights_of
    scenes = Path(__file__).resolve().parents[1] / "scenes"
    c = load_config(scenes / "refine.toml")
    d = RefineConfig()
    assert weights_of(c) == weights_of(d)
    assert {**c.to_json(), "weights": None} == {**d.to_json(), "weights": None}
    ls = load_config(scenes / "refine_sem_largesteps.toml", outer=1)
    assert ls.outer == 1 and ls.sem_band_px == 2.0 and not ls.front_first
    assert ls.sem_exclude == ("ears",)
    assert load_config(scenes / "refine_sem_largesteps.toml").outer == 3
    assert weights_of(ls).largesteps == 100.0 and weights_of(ls).photo == 0.0
    xv = load_config(scenes / "refine_xview.toml")
    assert xv.sem_edges == "contour" and xv.views == ("front", "left45", "right45", "left90", "right90")
    assert weights_of(xv).xview == 0.01 and xv.outer == 2 and not xv.warp and xv.xview_bundle
    assert xv.xview_rebundle and xv.xview_regauge == "icp_average"
    assert xv.xview_bundle_rounds == 4 and xv.xview_rebundle_rounds == 1
    # the alignment's start bundle is the same computation (a three-view refine run reuses it)
    from mitsuface.pipeline import ALIGN_BUNDLE
    assert all(getattr(xv, k) == v for k, v in ALIGN_BUNDLE.items())


def test_xview_bundle_stage_replaces_the_cameras_and_resumes(run, tmp_path):
    """[run] xview_bundle: a ``bundle`` stage after ``start`` writes every view's re-solved pose
    (full size, the alignment's intrinsics) and its statistics; prepare_0 uses those poses, and a
    resumed run recomputes nothing."""
    from mitsuface.camera import Camera
    subj, out, _ = run
    cfg = RefineConfig(**{**TINY, "outer": 1, "front_first": False, "xview_bundle": True},
                       weights={"xview": 0.01})
    r = tmp_path / "bundle"
    refine_capture(subj, r, cfg, progress=False, align_run=out / "align")
    info = json.loads((r / "bundle" / "bundle.json").read_text())
    assert info["points"] > 50 and info["regauge"] is not None
    assert info["reprojection_median_px"][1] <= info["reprojection_median_px"][0]
    for v in ("front", "left45"):
        a = Camera.from_json((out / "align" / "poses" / f"{v}.json").read_text())
        b = Camera.from_json((r / "bundle" / "poses" / f"{v}.json").read_text())
        p = Camera.from_json((r / "prepare_0" / f"{v}_camera.json").read_text())
        assert (a.width, a.height) == (b.width, b.height) and np.array_equal(a.K, b.K)
        assert np.array_equal(p.R, b.R) and np.array_equal(p.t, b.t)
    before = _mtimes(r)
    refine_capture(subj, r, cfg, progress=False, align_run=out / "align", resume=True)
    assert _mtimes(r) == before


def test_settle_cameras_repeats_the_bundle_from_its_own_cameras(monkeypatch):
    """settle_cameras: each round's bundle starts from the previous round's cameras; it stops
    once no camera turns by more than BUNDLE_SETTLE_DEG, records every round's largest move,
    and runs exactly once with xview_bundle_rounds = 1. (The bundle is replaced by a map that
    halves each camera's yaw error to a target: a contraction, like a bundle whose biased flow
    corrects a bad start part of the way.)"""
    import mitsuface.refine_run as rr
    from mitsuface.align_rigid import pose_change
    from mitsuface.camera import Camera
    from scipy.spatial.transform import Rotation

    def cam(yaw_deg):
        R = Rotation.from_euler("y", yaw_deg, degrees=True).as_matrix()
        return Camera(np.array([[500.0, 0, 256], [0, 500, 256], [0, 0, 1]]), 512, 512, R,
                      np.array([0.0, 0.0, 0.5]))
    target = {"front": 0.0, "left45": 45.0}
    calls, outs = [], []

    refs = []

    def fake(mesh, views, cams, photos, cfg, progress, k, ref=None):
        calls.append({v: cams[v] for v in views})
        refs.append(ref)
        out = {}
        for v in views:
            yaw = np.degrees(Rotation.from_matrix(cams[v].R).as_euler("yxz")[0])
            out[v] = cam(yaw + 0.5 * (target[v] - yaw))
        outs.append(out)
        return out, {"points": 1}
    monkeypatch.setattr(rr, "rebundle_cameras", fake)
    start = {"front": cam(4.0), "left45": cam(41.0)}
    new, info = rr.settle_cameras(None, ["front", "left45"], start, {},
                                  RefineConfig(xview_bundle_rounds=20), False, 0)
    moves = [r["max_rotation_deg"] for r in info["rounds"]]
    # 4° halved per round: moves 2, 1, 0.5, … until one is below the settle threshold
    assert len(calls) == len(moves) < 20 and moves[-1] < rr.BUNDLE_SETTLE_DEG <= moves[-2]
    assert np.allclose(moves[:3], [2.0, 1.0, 0.5], atol=1e-3)
    for ended, nxt in zip(outs, calls[1:]):            # round r + 1 starts where round r ended
        assert all(np.array_equal(ended[v].R, nxt[v].R) and np.array_equal(ended[v].t, nxt[v].t)
                   for v in target)
    assert pose_change(new["front"], cam(0.0))[0] < 2 * rr.BUNDLE_SETTLE_DEG
    assert info["points"] == 1
    calls.clear()
    _, info1 = rr.settle_cameras(None, ["front", "left45"], start, {},
                                 RefineConfig(xview_bundle_rounds=1), False, 0)
    assert len(calls) == 1 and len(info1["rounds"]) == 1
    # the ICP modes: "icp" re-gauges onto each round's input like the others; "icp_average"
    # onto the first round's input in every round (its half ICP map must not compound)
    assert all(r is None for r in refs)
    refs.clear()
    rr.settle_cameras(None, ["front", "left45"], start, {},
                      RefineConfig(xview_bundle_rounds=3, xview_regauge="icp_average"), False, 0)
    assert len(refs) == 3 and all(r == start for r in refs)


def test_xview_bundle_rounds_reach_the_bundle_stage(run, tmp_path):
    """[run] xview_bundle_rounds = 2: the bundle stage runs a second bundle from the first
    one's cameras (two entries in bundle.json "rounds"), so its poses differ from one round's."""
    poses = {}
    for n in (1, 2):
        info, cams = _bundle_stage(run, tmp_path / f"rounds{n}", xview_bundle_rounds=n)
        assert len(info["rounds"]) == n and info["rounds"][0]["max_rotation_deg"] >= 0
        poses[n] = cams["left45"]
    assert float(np.abs(poses[1].t - poses[2].t).max()) > 0


def test_xview_rebundle_rounds_set_the_later_outer_iterations_rounds(run, tmp_path, monkeypatch):
    """[run] xview_rebundle_rounds: the start bundle settles with xview_bundle_rounds, the
    re-bundle of outer iteration 1 with xview_rebundle_rounds (0: xview_bundle_rounds too). The
    bundle itself is replaced by a recorder that keeps the cameras."""
    import mitsuface.refine_run as rr
    subj, out, _ = run
    seen = []

    def record(mesh, views, cams, photos, cfg, progress, k, **kw):
        seen.append((k, cfg.xview_bundle_rounds))
        return {v: cams[v] for v in views}, {"points": 0, "rounds": []}
    monkeypatch.setattr(rr, "settle_cameras", record)
    for rb, want in ((1, [(0, 3), (1, 1)]), (0, [(0, 3), (1, 3)])):
        seen.clear()
        cfg = RefineConfig(**{**TINY, "outer": 2, "front_first": False, "xview_bundle": True,
                              "xview_bundle_rounds": 3, "xview_rebundle_rounds": rb},
                           weights={"xview": 0.01})
        refine_capture(subj, tmp_path / f"rb{rb}", cfg, progress=False, align_run=out / "align",
                       stop_after="prepare_1")
        assert seen == want


def test_sem_outer_keeps_l_sem_to_the_listed_outer_iterations(run, tmp_path, monkeypatch):
    """[run] sem_outer = [1]: the refinement of outer iteration 0 gets no flow (no L_sem), that
    of iteration 1 gets one per view; empty (the default) gives every iteration its flows."""
    import mitsuface.refine_geometry as rg
    subj, out, _ = run
    real, seen = rg.refine_views, []

    def record(mesh, views, *a, **kw):
        seen.append([v.flow is not None for v in views])
        return real(mesh, views, *a, **kw)
    monkeypatch.setattr(rg, "refine_views", record)
    for so, want in (((1,), [[False, False], [True, True]]), ((), [[True, True], [True, True]])):
        seen.clear()
        cfg = RefineConfig(**{**TINY, "front_first": False, "sem_outer": so})
        refine_capture(subj, tmp_path / f"so{len(so)}", cfg, progress=False,
                       align_run=out / "align", stop_after="refine_1")
        assert seen == want


def test_start_structure_begins_from_the_alignments_head_ply(run, tmp_path):
    """[run] start = "structure": v⁰ is the alignment's head.ply (here the identity head moved
    1 mm), start/landmark_fitted.ply the identity head; without head.ply a one-line InputError."""
    import shutil
    from mitsuface.errors import InputError
    from mitsuface.evaluate import load_mesh_file
    from mitsuface.project_photons import fitted_head
    from mitsuface.synth import write_mesh_files
    from mitsuface.template import load_template
    subj, out, _ = run
    al = tmp_path / "align"
    shutil.copytree(out / "align", al)
    ident = fitted_head(al, load_template("makehuman"))
    moved = ident.vertices + np.float32([0.0, 0.0, 0.001])
    cfg = RefineConfig(**{**TINY, "start": "structure"})
    with pytest.raises(InputError, match="head.ply"):
        refine_capture(subj, tmp_path / "r0", cfg, progress=False, align_run=al, stop_after="start")
    write_mesh_files(ident.with_vertices(moved), al, "head")
    refine_capture(subj, tmp_path / "r1", cfg, progress=False, align_run=al, stop_after="start")
    assert np.allclose(np.load(tmp_path / "r1" / "start" / "vertices.npy"), moved, atol=1e-7)
    assert np.allclose(load_mesh_file(tmp_path / "r1" / "start" / "landmark_fitted.ply").vertices,
                       ident.vertices, atol=1e-7)


def _bundle_stage(run, r, **overrides):
    """The tiny run's bundle stage alone into ``r`` with these [run] overrides → (bundle.json,
    {view: Camera})."""
    from mitsuface.camera import Camera
    subj, out, _ = run
    cfg = RefineConfig(**{**TINY, "outer": 1, "front_first": False, "xview_bundle": True,
                          **overrides}, weights={"xview": 0.01})
    refine_capture(subj, r, cfg, progress=False, align_run=out / "align", stop_after="bundle")
    info = json.loads((r / "bundle" / "bundle.json").read_text())
    return info, {v: Camera.from_json((r / "bundle" / "poses" / f"{v}.json").read_text())
                  for v in ("front", "left45")}


def test_xview_bundle_size_solves_the_cameras_on_the_larger_photos(run, tmp_path):
    """[run] xview_bundle_size: the bundle stage computes its cross-view flow on the photos at
    that size — at most the photos' own: 4096 asks for more than the capture's 192 px and gets 192
    (the refinement's is 96) — and still writes full-size poses with the alignment's intrinsics;
    the cameras differ from those of the 96-px bundle."""
    from mitsuface.camera import Camera
    subj, out, _ = run
    poses = {}
    for bsize in (0, 4096):
        info, poses[bsize] = _bundle_stage(run, tmp_path / f"bundle{bsize}", xview_bundle_size=bsize)
        assert info["size"] == (192 if bsize else TINY["size"]) and info["points"] > 50
    for v in ("front", "left45"):
        a = Camera.from_json((out / "align" / "poses" / f"{v}.json").read_text())
        b = poses[4096][v]
        assert (a.width, a.height) == (b.width, b.height) and np.array_equal(a.K, b.K)
    assert max(float(np.abs(poses[0][v].t - poses[4096][v].t).max()) for v in poses[0]) > 0


def test_xview_size_pairs_rescaled_to_the_refinement_size(run, tmp_path):
    """[run] xview_size: L_xview pairs computed on the 192-px photos and rescaled to the 96-px
    refinement (:func:`rescale_pairs`) put every sample where the 96-px camera projects its surface
    point (< 0.01 px) with s_i = f_96 / z_i; and refine_0 runs with them, recording the flow size."""
    from mitsuface.camera import Camera
    from mitsuface.cross_view import pair_terms
    from mitsuface.imageio import load_image
    from mitsuface.project_photons import _interp
    from mitsuface.refine_run import rescale_pairs, scale_camera
    from mitsuface.template import load_template
    subj, out, _ = run
    mesh = load_template("makehuman").mesh.with_vertices(np.load(out / "start" / "vertices.npy"))
    cams = {v: Camera.from_json((out / "align" / "poses" / f"{v}.json").read_text())
            for v in ("front", "left45")}
    img = {v: load_image(subj / "capture" / f"{v}.jpg") for v in cams}
    c192 = {v: scale_camera(c, 192) for v, c in cams.items()}
    face = np.ones(img["left45"].shape[:2], bool)
    pr = pair_terms(mesh, img["front"], c192["front"], img["left45"], c192["left45"], face, 256,
                    stride=4, src="front", dst="left45")
    assert len(pr.samples.face) > 50
    (small,) = rescale_pairs([pr], 0.5)
    c96 = scale_camera(cams["left45"], 96)
    X = _interp(mesh.vertices.astype(np.float64), mesh, small.samples.face, small.samples.bary)
    assert np.abs(c96.project(X) - small.samples.pixel).max() < 1e-2
    assert np.allclose(small.px_per_m, c96.fx / c96.to_camera(X)[:, 2], rtol=1e-3)
    assert np.array_equal(small.points, pr.points) and np.array_equal(small.normals, pr.normals)
    cfg = RefineConfig(**{**TINY, "outer": 1, "iters": 1, "front_first": False,
                          "xview_size": 192}, weights={"xview": 0.01})
    refine_capture(subj, tmp_path / "xs", cfg, progress=False, align_run=out / "align")
    info = json.loads((tmp_path / "xs" / "refine_0" / "history.json").read_text())["xview"]
    assert {p["flow_size_px"] for p in info.values()} == {192}


def test_xview_bundle_resolves_the_cameras_again_in_later_outer_iterations(run, tmp_path):
    """[run] xview_bundle with outer = 2: prepare_1 re-solves the cameras on v¹'s L_xview
    correspondences (its prepare.json carries the bundle statistics, no sliding re-alignment),
    and its poses differ from those refine_0 ended with while keeping the intrinsics."""
    from mitsuface.camera import Camera
    subj, out, _ = run
    cfg = RefineConfig(**{**TINY, "outer": 2, "front_first": False, "xview_bundle": True,
                          "realign_iters": 2}, weights={"xview": 0.01})
    r = tmp_path / "rebundle"
    refine_capture(subj, r, cfg, progress=False, align_run=out / "align")
    meta = json.loads((r / "prepare_1" / "prepare.json").read_text())
    assert meta["bundle"]["points"] > 50 and meta["bundle"]["regauge"] is not None
    assert meta["realign"] == {}
    moved = 0.0
    for v in ("front", "left45"):
        a = Camera.from_json((r / "refine_0" / "cameras" / f"{v}.json").read_text())
        p = Camera.from_json((r / "prepare_1" / f"{v}_camera.json").read_text())
        assert (a.width, a.height) == (p.width, p.height) and np.array_equal(a.K, p.K)
        moved = max(moved, float(np.abs(a.t - p.t).max()), float(np.abs(a.R - p.R).max()))
    assert moved > 0


def test_resegment_turn_measures_the_turn_relative_to_the_front():
    """:func:`resegment_turn`: 0° when view and front turned together (a change of gauge), the
    yaw added to the view alone otherwise, None when the segmentation's cameras are unknown."""
    from mitsuface.align_rigid import yawed_camera
    from mitsuface.camera import Camera
    from mitsuface.refine_run import _Photo, _turn, resegment_turn
    front = Camera.look_at((0, 0, 0.6), (0, 0, 0), fov_deg=30.0, width=64, height=64)
    side = yawed_camera(front, 45)
    p = _Photo("left45", np.zeros((64, 64, 3), np.uint8), np.zeros((64, 64), np.uint8), None,
               _turn(side, front))
    assert resegment_turn(p, side, front) == pytest.approx(0, abs=1e-4)
    assert resegment_turn(p, yawed_camera(side, 20), yawed_camera(front, 20)) == pytest.approx(0, abs=1e-4)
    assert resegment_turn(p, yawed_camera(side, 8), front) == pytest.approx(8, abs=1e-4)
    assert resegment_turn(_Photo("x", p.rgb8, p.seg, None), side, front) is None


def _silhouette_iou_to_truth(subj, t, view):
    """seg ↦ IoU of its non-background pixels with the truth label map's face of ``view``."""
    from mitsuface.segment_face import truth_to_seg
    truth = cv2.imread(str(subj / "truth" / f"labels_{view}.png"), cv2.IMREAD_UNCHANGED)
    truth = truth_to_seg(truth, t.region_names) > 0
    return lambda seg: ((seg > 0) & truth).sum() / ((seg > 0) | truth).sum()


def _align_without_landmarks(out, tmp_path, view):
    """A copy of the run's alignment in which ``view`` has no landmarks (as a profile the
    landmarker misses); returns (its folder, that view's aligned Camera)."""
    import shutil
    from mitsuface.camera import Camera
    al = tmp_path / "align"
    shutil.copytree(out / "align", al)
    (al / "landmarks" / f"{view}.json").unlink()
    return al, Camera.from_json((al / "poses" / f"{view}.json").read_text())


def _record_view_masks(monkeypatch, k):
    """Wrap refine_geometry.refine_views: each call appends views[k].mask to the returned list."""
    import mitsuface.refine_geometry as rg
    real, seen = rg.refine_views, []

    def record(mesh, views, *a, **kw):
        seen.append(views[k].mask.copy())
        return real(mesh, views, *a, **kw)
    monkeypatch.setattr(rg, "refine_views", record)
    return seen


def test_resegment_deg_remakes_a_segmentation_made_at_a_turned_camera(run, tmp_path, monkeypatch):
    """[run] resegment_deg: the left45 photo without landmarks was segmented from a prior
    rendered 12° off its camera (as a profile the landmarker misses is, from the pose prior);
    with resegment_deg = 5 prepare_0 segments it again from the render at the current camera,
    which matches the truth silhouette better, and refine_0 (also after a resume) uses that
    segmentation; with resegment_deg = 20 it is kept."""
    import dataclasses
    from mitsuface.align_rigid import yawed_camera
    from mitsuface.camera import Camera
    from mitsuface.detect_landmarks import load_rgb8
    from mitsuface.project_photons import _photo_path
    from mitsuface.segment_face import segment_face, truth_to_seg
    from mitsuface.synth import label_map
    from mitsuface.template import load_template
    subj, out, _ = run
    t = load_template("makehuman")
    al, cam = _align_without_landmarks(out, tmp_path, "left45")
    off = yawed_camera(cam, 12)
    (al / "poses_landmarks").mkdir(exist_ok=True)
    for v, c in (("front", Camera.from_json((al / "poses" / "front.json").read_text())), ("left45", off)):
        (al / "poses_landmarks" / f"{v}.json").write_text(c.to_json())
    mesh0 = t.mesh.with_vertices(np.load(out / "start" / "vertices.npy"))
    photo = load_rgb8(_photo_path(subj, al, "left45"))
    bad = segment_face(photo, None, prior=truth_to_seg(label_map(t, mesh0, off), t.region_names))
    cv2.imwrite(str(al / "segmentation" / "left45_photo.png"), bad)
    sil = _silhouette_iou_to_truth(subj, t, "left45")
    seen = _record_view_masks(monkeypatch, 1)
    cfg = RefineConfig(**{**TINY, "outer": 1, "front_first": False, "resegment_deg": 5.0})
    r = tmp_path / "reseg"
    refine_capture(subj, r, cfg, progress=False, align_run=al, stop_after="prepare_0")
    meta = json.loads((r / "prepare_0" / "prepare.json").read_text())
    assert meta["resegmented"] == {"left45": pytest.approx(12, abs=0.01)}
    new = cv2.imread(str(r / "prepare_0" / "left45_seg_photo.png"), cv2.IMREAD_UNCHANGED)
    assert sil(new) > sil(bad) + 0.02, (sil(new), sil(bad))
    refine_capture(subj, r, cfg, progress=False, align_run=al, resume=True, stop_after="refine_0")
    small = cv2.resize(new, seen[-1].shape[::-1], interpolation=cv2.INTER_NEAREST) > 0
    assert np.array_equal(seen[-1], small)
    kept = tmp_path / "kept"
    refine_capture(subj, kept, dataclasses.replace(cfg, resegment_deg=20.0), progress=False, align_run=al,
                   stop_after="refine_0")
    assert not (kept / "prepare_0" / "left45_seg_photo.png").exists()
    assert "resegmented" not in json.loads((kept / "prepare_0" / "prepare.json").read_text())
    old = cv2.resize(bad, seen[-1].shape[::-1], interpolation=cv2.INTER_NEAREST) > 0
    assert np.array_equal(seen[-1], old)


def test_resegment_check_keeps_the_segmentation_the_flow_explains_better(run):
    """:func:`resegment_check` ([run] resegment_guard): of two segmentations of the left45 photo,
    one rendered at its camera and one rendered 12° off, the flow to the render at the camera
    explains the first better, whichever of the two is the new one."""
    from mitsuface.align_rigid import yawed_camera
    from mitsuface.camera import Camera
    from mitsuface.refine_run import _Photo, resegment_check
    from mitsuface.segment_face import truth_to_seg
    from mitsuface.synth import label_map
    from mitsuface.template import load_template
    subj, out, _ = run
    t = load_template("makehuman")
    mesh0 = t.mesh.with_vertices(np.load(out / "start" / "vertices.npy"))
    cam = Camera.from_json((out / "align" / "poses" / "left45.json").read_text())
    good, off = (truth_to_seg(label_map(t, mesh0, c), t.region_names) for c in (cam, yawed_camera(cam, 12)))
    rgb = np.zeros(good.shape + (3,), np.uint8)
    pg, po = _Photo("left45", rgb, good, None), _Photo("left45", rgb, off, None)
    cfg = RefineConfig(**TINY)
    worse = resegment_check(t, mesh0, pg, po, cam, cfg)
    better = resegment_check(t, mesh0, po, pg, cam, cfg)
    assert not worse["kept"] and better["kept"], (worse, better)
    assert better["flow_iou_new"] == worse["flow_iou_old"] > better["flow_iou_old"]


def test_resegment_guard_rejects_a_segmentation_made_at_a_camera_turned_off(run, tmp_path, monkeypatch):
    """[run] resegment_guard: the left45 photo without landmarks was segmented at its right camera,
    but the refinement starts from a camera 12° off it (as a profile the bundle turned the wrong
    way); resegment_deg = 5 segments it again at that camera, which fits the truth silhouette
    worse. Without the guard that segmentation is used; with it, it is rejected
    (``left45_seg_photo_rejected.png``) and refine_0 (also after a resume) keeps the old one."""
    from mitsuface.align_rigid import yawed_camera
    from mitsuface.template import load_template
    subj, out, _ = run
    t = load_template("makehuman")
    al, cam = _align_without_landmarks(out, tmp_path, "left45")
    (al / "poses_landmarks").mkdir(exist_ok=True)
    (al / "poses_landmarks" / "front.json").write_text((al / "poses" / "front.json").read_text())
    (al / "poses_landmarks" / "left45.json").write_text(cam.to_json())
    (al / "poses" / "left45.json").write_text(yawed_camera(cam, 12).to_json())
    old = cv2.imread(str(al / "segmentation" / "left45_photo.png"), cv2.IMREAD_UNCHANGED)
    sil = _silhouette_iou_to_truth(subj, t, "left45")
    seen = _record_view_masks(monkeypatch, 1)
    base = {**TINY, "outer": 1, "front_first": False, "resegment_deg": 5.0}
    plain = tmp_path / "plain"
    refine_capture(subj, plain, RefineConfig(**base), progress=False, align_run=al, stop_after="prepare_0")
    made = cv2.imread(str(plain / "prepare_0" / "left45_seg_photo.png"), cv2.IMREAD_UNCHANGED)
    assert sil(made) < sil(old) - 0.02, (sil(made), sil(old))
    r = tmp_path / "guard"
    cfg = RefineConfig(**base, resegment_guard=True)
    refine_capture(subj, r, cfg, progress=False, align_run=al, stop_after="prepare_0")
    p0 = r / "prepare_0"
    meta = json.loads((p0 / "prepare.json").read_text())
    rec = json.loads((p0 / "left45_seg_photo.json").read_text())
    assert "resegmented" not in meta and meta["resegment_rejected"]["left45"]["turned_deg"] == pytest.approx(12, abs=0.01)
    assert rec["kept"] is False and rec["flow_iou_new"] < rec["flow_iou_old"]
    assert not (p0 / "left45_seg_photo.png").exists()
    assert np.array_equal(cv2.imread(str(p0 / "left45_seg_photo_rejected.png"), cv2.IMREAD_UNCHANGED), made)
    refine_capture(subj, r, cfg, progress=False, align_run=al, resume=True, stop_after="refine_0")
    small = cv2.resize(old, seen[-1].shape[::-1], interpolation=cv2.INTER_NEAREST) > 0
    assert np.array_equal(seen[-1], small)


def test_xview_min_samples_leaves_out_a_view_no_other_view_confirms(run, tmp_path):
    """[run] xview_min_samples: the left45 camera turned 25° off its aligned pose gives the L_xview
    pairs front ↔ left45 few samples (here 39, against 1190 at the aligned pose); with a floor of
    600 the start bundle leaves left45 out (``bundle.json`` "left_out"), its camera stays as
    aligned, and refine_0 refines the front view alone; at the aligned pose it stays in (the
    bundle keeps both views)."""
    import dataclasses
    import shutil
    from mitsuface.align_rigid import yawed_camera
    from mitsuface.camera import Camera
    subj, out, _ = run
    cfg = RefineConfig(**{**TINY, "outer": 1, "front_first": False, "xview_bundle": True,
                          "xview_bundle_rounds": 1, "xview_bundle_size": 192, "xview_min_samples": 600})
    for deg in (0, 25):
        al = tmp_path / f"align{deg}"
        shutil.copytree(out / "align", al)
        (al / "bundle.json").unlink(missing_ok=True)
        off = yawed_camera(Camera.from_json((al / "poses" / "left45.json").read_text()), deg)
        (al / "poses" / "left45.json").write_text(off.to_json())
        r = tmp_path / f"r{deg}"
        refine_capture(subj, r, cfg, progress=False, align_run=al, stop_after="bundle" if deg == 0 else "refine_0")
        b = json.loads((r / "bundle" / "bundle.json").read_text())
        if deg == 0:
            assert "left_out" not in b and sum(b["pair_samples"].values()) >= 600, b
        else:
            assert set(b["left_out"]) == {"left45"} and b["left_out"]["left45"] < 600, b
            h = json.loads((r / "refine_0" / "history.json").read_text())
            assert h["views"] == ["front"]
            kept = Camera.from_json((r / "bundle" / "poses" / "left45.json").read_text())
            assert np.allclose(kept.R, off.R) and np.allclose(kept.t, off.t)
    # without the floor the 39 samples are too few points for the bundle (xview_bundle.MIN_POINTS):
    # it keeps the cameras instead of failing in its re-gauge
    r = tmp_path / "nofloor"
    refine_capture(subj, r, dataclasses.replace(cfg, xview_min_samples=0), progress=False,
                   align_run=tmp_path / "align25", stop_after="bundle")
    b = json.loads((r / "bundle" / "bundle.json").read_text())
    assert "left_out" not in b and "skipped" in b and b["points"] < 50, b
    kept = Camera.from_json((r / "bundle" / "poses" / "left45.json").read_text())
    assert np.allclose(kept.R, off.R) and np.allclose(kept.t, off.t)
