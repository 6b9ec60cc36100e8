"""§4.2 photon projection: round trip, truth albedo, coverage and the specular falloff ablation.

The input photo is the exact ambient image of the truth subject, I(pixel) = albedo(uv(hit)) (what
the paper's rasterizer Ψ gives under ambient light L^a), at 256 px; texture 256².
"""
import cv2
import numpy as np
import pytest

from mitsuface.camera import Camera
from mitsuface.imageio import srgb_encode
from mitsuface.project_photons import (SurrogateTexture, project_photons, save_surrogate,
                                       uv_rasterize, visible_texels)
from mitsuface.render import raycast, render

SIZE, TEX = 256, 256
FACE_REGIONS = ("skin", "nose", "upper_lip", "lower_lip", "brow_left", "brow_right")


def albedo_image(mesh, albedo, cam):
    """(H, W, 3) exact ambient image: bilinear albedo lookup at each pixel centre's hit (0 on miss)."""
    rc = raycast(mesh, cam)
    m = rc["mask"]
    uv = np.einsum("nk,nkj->nj", rc["bary"][m], mesh.uv[mesh.face_uv[rc["face_id"][m]]])
    n = albedo.shape[0]
    pad = -len(uv) % 1024                 # cv2.remap maps must stay below 32767 columns
    mx = np.pad(uv[:, 0] * n - 0.5, (0, pad)).astype(np.float32).reshape(-1, 1024)
    my = np.pad((1 - uv[:, 1]) * n - 0.5, (0, pad)).astype(np.float32).reshape(-1, 1024)
    img = np.zeros((cam.height, cam.width, 3), np.float32)
    look = cv2.remap(albedo, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    img[m] = look.reshape(-1, 3)[:len(uv)]
    return img, rc


def psnr(a, b):
    return float(-10 * np.log10(np.mean((srgb_encode(a) - srgb_encode(b)) ** 2)))


@pytest.fixture(scope="module")
def scene():
    from mitsuface.synth import make_subject, view_camera
    from mitsuface.template import load_template
    t = load_template("makehuman")
    s = make_subject(t, 1, albedo_size=TEX)
    _, cam = view_camera("front", 1, SIZE)
    img, rc = albedo_image(s.mesh, s.albedo, cam)
    face_px = rc["mask"] & np.isin(t.region[rc["face_id"].clip(0)], [t.region_id(r) for r in FACE_REGIONS])
    prev = np.broadcast_to(np.median(s.albedo.reshape(-1, 3), 0), (TEX, TEX, 3)).astype(np.float32).copy()
    return {"t": t, "s": s, "cam": cam, "img": img, "face_px": face_px, "prev": prev}


@pytest.fixture(scope="module")
def projected(scene):
    return project_photons(scene["img"], scene["s"].mesh, scene["cam"], TEX, scene["prev"], p=4.0)


def test_round_trip_render_reproduces_the_image(scene, projected):
    tex, _ = projected
    s, cam = scene["s"], scene["cam"]
    want = render(s.mesh, s.albedo, cam, "ambient", spp=16)
    got = render(s.mesh, tex, cam, "ambient", spp=16)
    m = scene["face_px"]
    assert psnr(got[m], want[m]) >= 30.0
    # and the start (the previous texture) was far from it
    assert psnr(render(s.mesh, scene["prev"], cam, "ambient", spp=4)[m], want[m]) < 25.0


def test_texture_matches_truth_albedo_where_covered(scene, projected, capsys):
    tex, cov = projected
    skin = np.isin(scene["s"].uv_regions, [scene["t"].region_id(r) for r in FACE_REGIONS])
    c = (cov > 0.9) & skin
    assert c.sum() > 0.05 * TEX * TEX
    got, start = psnr(tex[c], scene["s"].albedo[c]), psnr(scene["prev"][c], scene["s"].albedo[c])
    with capsys.disabled():
        print(f"\ncovered skin texels: PSNR {got:.2f} dB (previous texture {start:.2f} dB)")
    assert got >= 30.0 and got > start + 4.0


def test_uncovered_texels_keep_prev_exactly(scene, projected):
    tex, cov = projected
    u = cov == 0
    assert u.sum() > 0.3 * TEX * TEX
    assert np.array_equal(tex[u], scene["prev"][u])
    assert cov.dtype == np.float32 and cov.shape == (TEX, TEX) and cov.min() >= 0 and cov.max() <= 1


def test_back_of_head_is_uncovered(scene, projected):
    _, cov = projected
    mesh = scene["s"].mesh
    face, bary = uv_rasterize(mesh, TEX)
    has = face >= 0
    X = np.einsum("nk,nkj->nj", bary[has], mesh.vertices[mesh.faces[face[has]]])
    back = np.zeros((TEX, TEX), bool)
    back[has] = X[:, 2] < -0.05          # head frame: the face looks along +Z
    assert back.sum() > 100
    assert cov[back].max() == 0


def test_falloff_lowers_error_near_silhouettes_when_misaligned(scene, capsys):
    s, cam = scene["s"], scene["cam"]
    K = cam.K.copy()
    K[0, 2] += 1.0                        # the photo is 1 px off the geometry
    shifted = Camera(K, cam.width, cam.height, cam.R, cam.t)
    img, _ = albedo_image(s.mesh, s.albedo, shifted)
    face, bary = uv_rasterize(s.mesh, TEX)
    f, b = face.reshape(-1), bary.reshape(-1, 3)
    idx = np.nonzero(f >= 0)[0]
    vis = visible_texels(s.mesh, cam, f[idx], b[idx])
    from mitsuface.scene import vertex_normals
    n = np.einsum("nk,nkj->nj", b[idx[vis["index"]]],
                  vertex_normals(s.mesh.vertices, s.mesh.faces)[s.mesh.faces[f[idx[vis["index"]]]]])
    r = vis["position"] - cam.center
    cos = -np.einsum("ij,ij->i", n / np.linalg.norm(n, axis=1, keepdims=True),
                     r / np.linalg.norm(r, axis=1, keepdims=True))
    skin = np.isin(s.uv_regions.reshape(-1)[idx[vis["index"]]],
                   [scene["t"].region_id(r) for r in ("skin", "neck", "ears")])
    band = idx[vis["index"]][(cos < 0.3) & skin]     # skin texels seen at > 72.5°
    assert len(band) > 200
    truth = s.albedo.reshape(-1, 3)[band]
    err = {}
    for p in (4.0, 0.0):
        tex, _ = project_photons(img, s.mesh, cam, TEX, scene["prev"], p=p)
        err[p] = float(np.sqrt(np.mean((srgb_encode(tex.reshape(-1, 3)[band]) - srgb_encode(truth)) ** 2)))
    with capsys.disabled():
        print(f"\nsilhouette-band RMSE (sRGB), 1 px misaligned: p=4 {err[4.0]:.4f}, p=0 {err[0.0]:.4f}")
    assert err[4.0] < 0.5 * err[0.0]


def test_save_surrogate_writes_three_files(tmp_path, projected):
    tex, cov = projected
    paths = save_surrogate(tmp_path, "front", SurrogateTexture(tex, cov, "front"))
    names = sorted(q.name for q in (tmp_path / "surrogate").iterdir())
    assert names == ["front.exr", "front.png", "front_coverage.png"]
    from mitsuface.imageio import load_image
    assert np.allclose(load_image(paths["exr"]), tex)
    c8 = cv2.imread(str(paths["coverage"]), cv2.IMREAD_UNCHANGED)
    assert c8.shape == cov.shape and c8.dtype == np.uint8


def test_bad_input_names_what_was_expected(scene):
    s, cam = scene["s"], scene["cam"]
    with pytest.raises(ValueError, match="camera is 256x256"):
        project_photons(np.zeros((10, 10, 3), np.float32), s.mesh, cam, 64)
    with pytest.raises(ValueError, match=r"\(H, W, 3\)"):
        project_photons(np.zeros((256, 256), np.float32), s.mesh, cam, 64)
    with pytest.raises(ValueError, match=r"\(64, 64, 3\) prev_texture"):
        project_photons(scene["img"], s.mesh, cam, 64, np.zeros((32, 32, 3), np.float32))
    with pytest.raises(TypeError):
        save_surrogate("/tmp", "front", np.zeros((4, 4, 3)))


def test_uv_raster_cache_matches_and_is_keyed_on_the_uv_layout(scene):
    from mitsuface.project_photons import uv_raster_cached
    mesh = scene["s"].mesh
    face, bary = uv_raster_cached(mesh, 64)
    ref_face, ref_bary = uv_rasterize(mesh, 64)
    assert np.array_equal(face, ref_face) and np.array_equal(bary, ref_bary)
    again = uv_raster_cached(mesh.with_vertices(mesh.vertices * 1.1), 64)   # same UVs: reused
    assert again[0] is face and not face.flags.writeable
    uv2 = mesh.uv.copy()
    uv2[:, 0] = 1.0 - uv2[:, 0]                                              # mirrored layout
    from dataclasses import replace
    other = uv_raster_cached(replace(mesh, uv=uv2), 64)[0]
    assert other is not face and np.array_equal(other, uv_rasterize(replace(mesh, uv=uv2), 64)[0])


def test_scored_classes_rule():
    """Every class present in either map counts (a class the photo lacks scores 0); a closed
    mouth's 1-px lip line is not inner_mouth in any map (merge_thin_mouth), a thick one stays."""
    from mitsuface.project_photons import class_iou, mean_class_iou, scored_classes
    from mitsuface.segment_face import merge_thin_mouth
    ref = np.zeros((40, 40), np.uint8)
    ref[5:35, 5:35] = 1                    # skin, thick
    ref[10:20, 10:20] = 2                  # nose, thick
    ref[22:25, 10:30] = 3                  # upper lip
    ref[26:29, 10:30] = 4                  # lower lip
    ref[25, 10:30] = 5                     # inner_mouth, 1 px lip line
    ref[30:33, 10:13] = 8                  # eye_left
    seg = ref.copy()
    seg[30:33, 10:13] = 1                  # the photo lacks eye_left
    seg[24:27, 10:30] = 5                  # and has a 3-px open mouth
    ref2, seg2 = merge_thin_mouth(ref), merge_thin_mouth(seg)
    assert not (ref2 == 5).any()
    assert (ref2 == 3).sum() + (ref2 == 4).sum() == (ref == 3).sum() + (ref == 4).sum() + 20
    assert np.array_equal(ref2[ref != 5], ref[ref != 5])        # only the line changed
    assert np.array_equal(seg2, seg)                             # a 3-px opening is a mouth
    both = ["skin", "nose", "upper_lip", "lower_lip", "inner_mouth", "eye_left"]
    assert scored_classes(seg2, ref2) == both                   # present in either map
    assert set(class_iou(seg2, ref2)) == set(both)
    assert mean_class_iou(ref2, ref2, scored_classes(ref2, ref2)) == 1.0
    assert mean_class_iou(seg2, ref2, ["eye_left"]) == 0.0      # missing in the photo: 0


def test_merge_thin_mouth_scales_with_the_face():
    """The lip-line width limit grows with the face: a 4-px line is a lip line on a face of
    √area 600 px (limit 6 px), an 8-px opening is a mouth; on a small face 4 px is a mouth."""
    from mitsuface.segment_face import merge_thin_mouth
    big = np.zeros((640, 640), np.uint8)
    big[20:620, 20:620] = 1
    big[300:320, 200:400] = 3
    big[324:344, 200:400] = 4
    line = big.copy()
    line[320:324, 200:400] = 5                                   # 4 px
    assert not (merge_thin_mouth(line) == 5).any()
    mouth = big.copy()
    mouth[316:324, 200:400] = 5                                  # 8 px
    assert (merge_thin_mouth(mouth) == 5).sum() == (mouth == 5).sum()
    small = np.zeros((60, 60), np.uint8)
    small[5:55, 5:55] = 1
    small[30:34, 10:40] = 5                                      # 4 px on a 50-px face
    assert (merge_thin_mouth(small) == 5).sum() == (small == 5).sum()


def test_photo_path_finds_the_runs_downscaled_copy_after_the_run_moved(tmp_path):
    """_photo_path: the image ``poses/<view>.info.json`` names when it exists; when it does not
    (the run folder was renamed, e.g. refine's align.partial → align) the run's own downscaled
    ``capture/`` copy (``align --max-size``) before the original, full-size capture."""
    import json
    from mitsuface.project_photons import _photo_path
    cap, run = tmp_path / "cap", tmp_path / "run"
    (cap).mkdir()
    (run / "poses").mkdir(parents=True)
    (run / "capture").mkdir()
    for f in (cap / "front.jpg", run / "capture" / "front.jpg", cap / "left45.jpg"):
        f.write_bytes(b"x")
    info = run / "poses" / "front.info.json"
    info.write_text(json.dumps({"image": str(cap / "front.jpg")}))
    assert _photo_path(cap, run, "front") == cap / "front.jpg"
    info.write_text(json.dumps({"image": str(tmp_path / "run.partial" / "capture" / "front.jpg")}))
    assert _photo_path(cap, run, "front") == run / "capture" / "front.jpg"
    assert _photo_path(cap, run, "left45") == cap / "left45.jpg"
