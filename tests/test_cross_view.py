"""L_xview (mitsuface.cross_view): the cross-view texture flow recovers a known depth error."""
import numpy as np
import pytest

from mitsuface.camera import Camera
from mitsuface.types import Mesh


def grid_plane(n: int = 24, size: float = 0.16, z: float = 0.0) -> Mesh:
    """n × n vertex grid in the plane Z = z facing +Z, UV = the unit square."""
    s = np.linspace(-size / 2, size / 2, n)
    X, Y = np.meshgrid(s, s)
    V = np.stack([X.ravel(), Y.ravel(), np.full(n * n, z)], 1).astype(np.float32)
    uv = np.stack([(X.ravel() + size / 2) / size, (Y.ravel() + size / 2) / size], 1).astype(np.float32)
    i = np.arange(n - 1)
    a = (i[:, None] * n + i[None, :]).ravel()
    F = np.concatenate([np.stack([a, a + 1, a + n + 1], 1), np.stack([a, a + n + 1, a + n], 1)]).astype(np.int32)
    return Mesh(V, F, uv, F.copy())


def speckle(size: int = 512, seed: int = 3) -> np.ndarray:
    """(size, size, 3) linear RGB blurred noise (features of a few texels), like skin detail."""
    import cv2
    rng = np.random.default_rng(seed)
    g = cv2.GaussianBlur(rng.random((size, size)).astype(np.float32), (0, 0), 2.0)
    g = (g - g.min()) / (g.max() - g.min())
    return np.stack([0.2 + 0.6 * g, 0.15 + 0.5 * g, 0.1 + 0.4 * g], -1).astype(np.float32)


def _triangulate(cj: Camera, uj: np.ndarray, ck: Camera, uk: np.ndarray) -> np.ndarray:
    """Midpoints of the closest points of the rays through uj (camera j) and uk (camera k)."""
    oj, dj = cj.pixel_rays(uj)
    ok, dk = ck.pixel_rays(uk)
    w = oj - ok
    a, b, c = (dj * dj).sum(1), (dj * dk).sum(1), (dk * dk).sum(1)
    d, e = (dj * w).sum(1), (dk * w).sum(1)
    den = a * c - b * b
    s, t = (b * e - c * d) / den, (a * e - b * d) / den
    return 0.5 * ((oj + s[:, None] * dj) + (ok + t[:, None] * dk))


@pytest.mark.parametrize("dz,flow", [(0.004, "medium"), (-0.003, "medium"), (0.004, "fine"),
                                     (0.004, "fine_warp")])
def test_pair_terms_triangulate_the_true_depth(dz, flow):
    """Photos of a speckled plane at Z = dz; the start mesh is the plane at Z = 0. The two
    targets of each sample (photo k's flow, photo j's source pixel) triangulate to Z ≈ dz."""
    from mitsuface.cross_view import pair_terms
    from mitsuface.refine_run import render_view
    tex = speckle()
    truth, start = grid_plane(z=dz), grid_plane(z=0.0)
    cams = {y: Camera.look_at((0.5 * np.sin(np.radians(y)), 0.0, 0.5 * np.cos(np.radians(y))),
                              (0, 0, 0), fov_deg=22.0, width=192, height=192) for y in (-20, 20)}
    photos = {y: render_view(truth, tex, c, spp=16) for y, c in cams.items()}
    face = render_view(truth, np.ones_like(tex), cams[20], spp=4).mean(-1) > 0.5
    pr = pair_terms(start, photos[-20], cams[-20], photos[20], cams[20], face, 512, stride=3,
                    flow=flow)
    assert pr.info["samples"] > 300
    X = _triangulate(cams[-20], pr.target_j, cams[20], pr.target_k)
    z = np.median(X[:, 2])
    assert np.allclose(pr.points, X, atol=1e-6)   # the module's own triangulation
    assert abs(np.median(pr.points[:, 2]) - dz) < 0.15 * abs(dz)
    # start: every sample at Z = 0; the parallax says Z = dz (within 15 % of the 3–4 mm error)
    assert abs(z - dz) < 0.15 * abs(dz), (z, dz, pr.info)
    # and the target in the source view is where the sample already projects (photo j's pixel)
    P = np.zeros((len(pr.samples.face), 3))
    for c in range(3):
        P += pr.samples.bary[:, c:c + 1] * start.vertices[start.faces[pr.samples.face, c]]
    assert np.abs(cams[-20].project(P) - pr.target_j).max() < 1e-3


def test_one_contrast_mask_for_both_images_keeps_the_flow_off_a_segmentation_edge():
    """The start mesh is the truth (a speckled plane), but photo k's face segmentation misses a
    band that the render covers (as a photo segmentation leaves out hair the head mesh has). With
    each image's own mask the two contrast images have edges in different places, and near photo
    k's edge the triangulated points leave the plane; with their intersection for both
    (``contrast_mask="both"``) the 90th percentile of that error near the edge is under 0.7 × as
    large (measured 0.10 against 0.18 mm)."""
    from mitsuface.cross_view import pair_terms
    from mitsuface.refine_run import render_view
    tex = speckle()
    plane = grid_plane(z=0.0)
    cams = {y: Camera.look_at((0.5 * np.sin(np.radians(y)), 0.0, 0.5 * np.cos(np.radians(y))),
                              (0, 0, 0), fov_deg=22.0, width=192, height=192) for y in (-20, 20)}
    photos = {y: render_view(plane, tex, c, spp=16) for y, c in cams.items()}
    face = render_view(plane, np.ones_like(tex), cams[20], spp=4).mean(-1) > 0.5
    cols = np.nonzero(face.any(0))[0]
    edge = cols[0] + int(0.35 * (cols[-1] - cols[0]))
    face[:, :edge] = False
    err = {}
    for cm in ("own", "both"):
        pr = pair_terms(plane, photos[-20], cams[-20], photos[20], cams[20], face, 512, stride=2,
                        contrast_mask=cm)
        near = pr.samples.pixel[:, 0] < edge + 12
        assert near.sum() > 200
        err[cm] = float(np.percentile(np.abs(pr.points[near, 2]), 90))
    assert err["both"] < 0.7 * err["own"], err
    with pytest.raises(ValueError, match="contrast_mask"):
        pair_terms(plane, photos[-20], cams[-20], photos[20], cams[20], face, 512, contrast_mask="x")


def test_warped_flow_recovers_a_varying_shift_the_plain_flow_shrinks():
    """A speckle image moved by a known smooth field (2 px rms, varying over ~15 px): OpenCV DIS
    with the medium preset recovers only part of the field (its gain, the least-squares slope of
    the found flow on the true one, is well under 1); the "fine_warp" settings (finest scale,
    then DIS again on the residual after warping, :data:`mitsuface.cross_view.WARP_PASSES`)
    recover it with a gain within 2 % of 1 and a smaller end-point error."""
    import cv2
    from mitsuface.cross_view import texture_flow
    a = speckle(384, seed=5).mean(-1)
    a = (a - a.mean()) / a.std()
    h, w = a.shape
    xs, ys = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    n = np.random.default_rng(1).standard_normal((h, w, 2)).astype(np.float32)
    d = np.stack([cv2.GaussianBlur(n[..., i], (0, 0), 15.0) for i in range(2)], -1)
    d *= 2.0 / d.std()
    b = cv2.remap(a, xs - d[..., 0], ys - d[..., 1], cv2.INTER_CUBIC)   # b(q) = a(q − d)
    g = d.copy()   # the true flow: b(p + g(p)) = a(p), g(p) = d(p + g(p))
    for _ in range(30):
        g = cv2.remap(d, xs + g[..., 0], ys + g[..., 1], cv2.INTER_LINEAR)
    inner = np.zeros((h, w), bool)
    inner[40:-40, 40:-40] = True
    out = {}
    for st in ("medium", "fine_warp"):
        f, ok = texture_flow(a, b, st)
        sel = inner & ok
        gain = float((f[sel] * g[sel]).sum() / (g[sel] ** 2).sum())
        out[st] = (gain, float(np.median(np.linalg.norm(f[sel] - g[sel], axis=1))))
    assert out["medium"][0] < 0.97, out
    assert abs(out["fine_warp"][0] - 1) < 0.02, out
    assert out["fine_warp"][1] < 0.6 * out["medium"][1], out


def test_local_contrast_removes_smooth_shading():
    """Two images that differ by a smooth gain (the light) have the same local contrast."""
    from mitsuface.cross_view import local_contrast
    tex = speckle(192)
    yy, xx = np.mgrid[0:192, 0:192] / 192.0
    gain = (0.6 + 0.8 * xx * yy)[..., None]
    m = np.ones((192, 192), bool)
    a, b = local_contrast(tex, m, 3.0), local_contrast(tex * gain, m, 3.0)
    inner = (slice(12, -12), slice(12, -12))
    assert np.corrcoef(a[inner].ravel(), b[inner].ravel())[0, 1] > 0.97


def _plane_xview_views(dz: float) -> tuple:
    """(start plane at Z = 0, [RefineView] of the speckled plane at Z = dz seen from ±20° with
    their L_xview terms on the start, the two cameras)."""
    from mitsuface.cross_view import pair_terms
    from mitsuface.refine_geometry import RefineView
    from mitsuface.refine_run import render_view
    tex = speckle()
    truth, start = grid_plane(z=dz), grid_plane(z=0.0)
    cams = [Camera.look_at((0.5 * np.sin(np.radians(y)), 0.0, 0.5 * np.cos(np.radians(y))),
                           (0, 0, 0), fov_deg=22.0, width=192, height=192) for y in (-20, 20)]
    photos = [render_view(truth, tex, c, spp=16) for c in cams]
    faces = [render_view(truth, np.ones_like(tex), c, spp=4).mean(-1) > 0.5 for c in cams]
    terms = [[], []]
    for j, k in ((0, 1), (1, 0)):
        pr = pair_terms(start, photos[j], cams[j], photos[k], cams[k], faces[k], 512, stride=3)
        terms[k].append(pr.term())
    return start, [RefineView(tex, c, p, f, xview=tuple(t))
                   for c, p, f, t in zip(cams, photos, faces, terms)], cams


def test_refine_views_with_xview_moves_the_plane_to_the_true_depth():
    """refine_views with L_xview only (no L_photo, no L_sem): the start plane at Z = 0 moves to
    the photographed plane's Z = 4 mm (L_edge / L_laplace do not resist a translation)."""
    from mitsuface.refine_geometry import Weights, refine_views
    dz = 0.004
    start, views, _ = _plane_xview_views(dz)
    w = Weights(photo=0.0, sem=0.0, xview=1e-2, lr=2e-4)
    res = refine_views(start, views, 120, w)
    z = float(np.median(res.mesh.vertices[:, 2]))
    assert res.history["L_xview"][-1] < 0.2 * res.history["L_xview"][0]
    assert abs(z - dz) < 0.25 * dz, z
    # off (xview = 0) the same views leave the plane where it was
    still = refine_views(start, views, 5, Weights(photo=0.0, sem=0.0, lr=2e-4))
    assert np.abs(still.mesh.vertices - start.vertices).max() == 0.0


def test_head_motion_moves_the_whole_plane_at_no_regularizer_cost():
    """Weights.head_lr: with the vertex step at 0 only the rigid head motion g can move the
    plane; L_xview brings it to the photographed Z = 4 mm, L_edge / L_laplace stay 0 (they see
    the vertices before g), and the numpy and Dr.Jit forms of head_motion agree."""
    import drjit as dr
    from mitsuface.backend import mitsuba
    from mitsuface.refine_geometry import Weights, head_motion, refine_views
    dz = 0.004
    start, views, cams = _plane_xview_views(dz)
    res = refine_views(start, views, 120, Weights(photo=0.0, sem=0.0, xview=1e-2, lr=0.0, head_lr=0.5))
    d = res.mesh.vertices - start.vertices
    assert abs(float(np.median(d[:, 2])) - dz) < 0.15 * dz, res.history["head_motion"]
    assert max(res.history["L_laplace"]) == 0.0 and max(res.history["L_edge"]) == 0.0
    assert res.history["L_xview"][-1] < 0.2 * res.history["L_xview"][0]
    assert abs(res.history["head_motion"]["translation_mm"] - 4.0) < 0.6
    # head_warmup: for its first iterations only g moves, however large the vertex step
    warm = refine_views(start, views, 30, Weights(photo=0.0, sem=0.0, xview=1e-2, lr=2e-4,
                                                  head_lr=0.5, head_warmup=30))
    assert max(warm.history["L_laplace"]) == 0.0 and warm.history["head_motion"]["translation_mm"] > 1.0
    # without it (head_lr = 0) and lr = 0 nothing moves
    still = refine_views(start, views, 5, Weights(photo=0.0, sem=0.0, xview=1e-2, lr=0.0))
    assert np.abs(still.mesh.vertices - start.vertices).max() == 0.0
    mi = mitsuba()
    g = np.array([3.0, -2.0, 1.5, 4.0, -1.0, 2.0])
    c = start.vertices.mean(0)
    a = head_motion(start.vertices.astype(np.float64), g, c, cams[0])
    b = head_motion(mi.Float(start.vertices.astype(np.float32).ravel()), mi.Float(g), c, cams[0])
    assert np.allclose(np.array(b).reshape(-1, 3), a, atol=1e-6)
    R = head_motion(np.eye(3) + c, g, c, cams[0]) - head_motion(c[None], g, c, cams[0])
    assert np.allclose(R @ R.T, np.eye(3), atol=1e-9)            # a rotation: rigid
    assert float(dr.width(b)) == start.vertices.size


def test_xview_pnp_puts_a_turned_camera_back():
    """A curved speckled surface seen from −20° and +20°; the +20° camera is placed 2° too far
    round. PnP on the front photo's L_xview correspondences (exact geometry) puts it back."""
    from mitsuface.refine_run import render_view, xview_pnp
    tex = speckle()
    m = grid_plane(n=32)
    V = m.vertices.copy()
    V[:, 2] = -3.0 * (V[:, 0] ** 2 + V[:, 1] ** 2)           # a bowl, 19 mm deep at the corners
    surf = m.with_vertices(V.astype(np.float32))

    def cam(y):
        r = np.radians(y)
        return Camera.look_at((0.5 * np.sin(r), 0.0, 0.5 * np.cos(r)), (0, 0, 0), fov_deg=22.0,
                              width=192, height=192)
    truth = {"front": cam(-20.0), "side": cam(20.0)}
    photos = {v: render_view(surf, tex, c, spp=16) for v, c in truth.items()}
    face = {v: render_view(surf, np.ones_like(tex), c, spp=4).mean(-1) > 0.5 for v, c in truth.items()}
    wrong = cam(22.0)
    small = {"front": (photos["front"], truth["front"], face["front"]),
             "side": (photos["side"], wrong, face["side"])}

    def err(c):
        R = c.R @ truth["side"].R.T
        return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))))
    assert err(wrong) > 1.9
    out, info = xview_pnp(surf, "front", small, 512)
    assert info["side"]["taken"], info
    assert err(out["side"][1]) < 0.3, (err(out["side"][1]), info)
    assert 1e3 * np.linalg.norm(out["side"][1].center - truth["side"].center) < 3.0, info
    assert out["front"][1] is truth["front"]                  # the front camera is the gauge


def test_relight_ratio_matches_the_renderer():
    """A white dome rendered under two SH lightings (Mitsuba path tracer): the ratio of the
    renders is relight_ratio's E_to / E_from of the dome's normals."""
    from mitsuface.cross_view import relight_ratio
    from mitsuface.estimate_lighting import head_rotation
    from mitsuface.render import raycast, render
    from mitsuface.types import LightingSH
    m = grid_plane(n=40)
    V = m.vertices.copy()
    V[:, 2] = -3.0 * (V[:, 0] ** 2 + V[:, 1] ** 2)
    dome = m.with_vertices(V.astype(np.float32))
    cam = Camera.look_at((0.0, 0.0, 0.5), (0, 0, 0), fov_deg=22.0, width=96, height=96)
    a = np.zeros((9, 3), np.float32)
    a[0], a[2], a[3] = 0.8, 0.15, 0.1                       # ambient + a light from +z and +x
    b = (head_rotation(60.0) @ a).astype(np.float32)          # the head turned 60°
    white = np.ones((64, 64, 3), np.float32)
    ia = render(dome, white, cam, LightingSH(a), spp=256)
    ib = render(dome, white, cam, LightingSH(b), spp=256)
    rc = raycast(dome, cam)
    inner = rc["mask"] & (np.hypot(*np.meshgrid(np.arange(96) - 47.5, np.arange(96) - 47.5)) < 30)
    want = (ib / np.maximum(ia, 1e-6))[inner].mean(-1)
    got = relight_ratio(dome, rc, a, b)[inner].mean(-1)
    assert np.ptp(got) > 0.1                                  # the ratio varies over the dome
    assert np.median(np.abs(got / want - 1)) < 0.03, (np.median(got), np.median(want))
    assert np.allclose(relight_ratio(dome, rc, a, a)[rc["mask"]], 1.0)
    assert (relight_ratio(dome, rc, a, b)[~rc["mask"]] == 1.0).all()


def test_xview_exclude_drops_the_samples_of_the_excluded_faces():
    """[run] xview_exclude (refine_run._with_xview's drop_faces): the left half of the plane's
    faces excluded, the L_xview terms keep exactly the samples on the other faces, unchanged."""
    from mitsuface.refine_geometry import RefineView
    from mitsuface.refine_run import RefineConfig, _with_xview, render_view
    tex = speckle()
    truth, start = grid_plane(z=0.004), grid_plane(z=0.0)
    names = ("front", "left45")
    cams = {v: Camera.look_at((0.5 * np.sin(np.radians(y)), 0.0, 0.5 * np.cos(np.radians(y))),
                              (0, 0, 0), fov_deg=22.0, width=192, height=192)
            for v, y in zip(names, (-20, 20))}
    small = {v: (render_view(truth, tex, c, spp=16), c,
                 render_view(truth, np.ones_like(tex), c, spp=4).mean(-1) > 0.5)
             for v, c in cams.items()}
    rviews = [RefineView(tex, cams[v], small[v][0], small[v][2]) for v in names]
    cfg = RefineConfig(texture_size=512)
    drop = start.vertices[start.faces].mean(1)[:, 0] < 0.0
    full, _ = _with_xview(start, list(names), rviews, small, cfg, False, 0)
    part, info = _with_xview(start, list(names), rviews, small, cfg, False, 0, drop_faces=drop)
    for a, b, (j, d) in zip(full, part, (("left45", "front"), ("front", "left45"))):
        (fa, Xa, na, sa), = a.xview
        (fb, Xb, nb, sb), = b.xview
        keep = ~drop[fa.face]
        assert keep.sum() > 100 and (~keep).sum() > 100       # both halves were sampled
        assert info[f"{j}->{d}"]["samples_excluded"] == int((~keep).sum())
        assert not drop[fb.face].any()
        assert np.array_equal(fb.face, fa.face[keep]) and np.array_equal(Xb, Xa[keep])
        assert np.array_equal(nb, na[keep]) and np.array_equal(sb, sa[keep])
        assert np.array_equal(fb.pixel, fa.pixel[keep]) and np.array_equal(fb.bary, fa.bary[keep])
