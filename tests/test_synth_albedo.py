"""Synthetic-subject albedo (mitsuface.synth_albedo) and phone camera (mitsuface.phone_camera).

Uses a tiny hand-made UV layout (one quad per region) rather than a real template.
"""
import colorsys

import numpy as np
import pytest

from mitsuface import phone_camera as pc
from mitsuface import synth_albedo as sa
from mitsuface.errors import InputError
from mitsuface.types import REGION_NAMES, Mesh

LAYOUT = {  # region: (u0, v0, u1, v1); later entries are drawn on top of "skin"
    "skin": (0.0, 0.30, 1.0, 0.78), "scalp": (0.05, 0.80, 0.95, 0.98),
    "nose": (0.42, 0.45, 0.58, 0.60), "upper_lip": (0.35, 0.22, 0.65, 0.28),
    "lower_lip": (0.35, 0.15, 0.65, 0.21), "mouth_interior": (0.70, 0.15, 0.80, 0.25),
    "brow_left": (0.55, 0.66, 0.80, 0.72), "brow_right": (0.20, 0.66, 0.45, 0.72),
    "eye_left": (0.82, 0.02, 0.97, 0.14), "eye_right": (0.03, 0.02, 0.18, 0.14),
    "ears": (0.85, 0.17, 0.97, 0.27), "neck": (0.20, 0.02, 0.70, 0.12),
}


def tiny_mesh(layout=LAYOUT):
    uv, fuv, reg = [], [], []
    for name, (u0, v0, u1, v1) in layout.items():
        b = len(uv)
        uv += [(u0, v0), (u1, v0), (u1, v1), (u0, v1)]
        fuv += [(b, b + 1, b + 2), (b, b + 2, b + 3)]
        reg += [REGION_NAMES.index(name)] * 2
    uv = np.array(uv, np.float32)
    fuv = np.array(fuv, np.int32)
    verts = np.zeros((len(uv), 3), np.float32)
    verts[:, :2] = uv
    return Mesh(verts, fuv.copy(), uv, fuv), np.array(reg, np.int16)


@pytest.fixture(scope="module")
def region_map():
    mesh, reg = tiny_mesh()
    return sa.rasterize_uv_regions(mesh, reg, 256)


@pytest.fixture(scope="module")
def region_map_512():
    mesh, reg = tiny_mesh()
    return sa.rasterize_uv_regions(mesh, reg, 512)


def srgb(x):
    x = np.clip(x, 0, 1)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)


def luminance(x):
    return x @ np.array([0.2126, 0.7152, 0.0722], np.float32)


def mask(rm, *names):
    return np.isin(rm, [REGION_NAMES.index(n) for n in names])


# --- UV rasterisation --------------------------------------------------------------------

def test_rasterize_half_square_exact():
    uv = np.array([[0, 0], [1, 0], [0, 1]], np.float32)
    f = np.array([[0, 1, 2]], np.int32)
    mesh = Mesh(np.zeros((3, 3), np.float32), f, uv, f)
    idx = sa.uv_face_index(mesh, 4)
    # Texel centres with u + v <= 1, i.e. col <= row in the top-row-first image.
    expected = np.where(np.arange(4)[None, :] <= np.arange(4)[:, None], 0, -1)
    np.testing.assert_array_equal(idx, expected)


def test_rasterize_regions_labels(region_map):
    rm = region_map
    assert rm.shape == (256, 256) and rm.dtype == np.int16
    # The texel at UV (u, v) sits at row = (1 - v) * H, col = u * W.
    for name, (u0, v0, u1, v1) in LAYOUT.items():
        u, v = ((u0 + u1) / 2, (v0 + v1) / 2) if name != "skin" else (0.1, 0.5)
        r, c = int((1 - v) * 256), int(u * 256)
        assert REGION_NAMES[rm[r, c]] == name
    assert rm[255, 128 + 80] == -1          # between neck and ear quads: no face
    assert set(np.unique(rm)) == set(range(-1, len(REGION_NAMES)))


def test_rasterize_rejects_bad_region_shape():
    mesh, reg = tiny_mesh()
    with pytest.raises(InputError, match="region labels"):
        sa.rasterize_uv_regions(mesh, reg[:-1], 64)


# --- colour model ------------------------------------------------------------------------

def test_lut_matches_colour_sd_to_xyz():
    import warnings
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        import colour
    r = sa.skin_reflectance(0.04, 0.006)
    sd = colour.SpectralDistribution(dict(zip(sa.WAVELENGTHS, r)))
    shape = colour.SpectralShape(380, 780, 10)
    cmfs = colour.MSDS_CMFS["CIE 1931 2 Degree Standard Observer"].copy().align(shape)
    d65 = colour.SDS_ILLUMINANTS["D65"].copy().align(shape)
    xyz = colour.sd_to_XYZ(sd, cmfs, d65, method="Integration") / 100
    s = colour.models.RGB_COLOURSPACE_sRGB
    ref = colour.XYZ_to_RGB(xyz, s, illuminant=s.whitepoint, chromatic_adaptation_transform=None)
    got = sa.chromophores_to_rgb(np.full((1, 1), 0.04), np.full((1, 1), 0.006))[0, 0]
    np.testing.assert_allclose(got, ref, atol=3e-3)
    # White (no absorbers) must come out near-neutral: the model's normalisation is sane.
    white = sa.reflectance_to_linear_srgb(np.ones(len(sa.WAVELENGTHS)))
    np.testing.assert_allclose(white, 1.0, atol=2e-3)


def test_deterministic_per_seed(region_map):
    a1, t1 = sa.skin_albedo(region_map, REGION_NAMES, 7)
    a2, t2 = sa.skin_albedo(region_map, REGION_NAMES, 7)
    a3, _ = sa.skin_albedo(region_map, REGION_NAMES, 8)
    assert a1.dtype == np.float32 and a1.shape == (256, 256, 3)
    np.testing.assert_array_equal(a1, a2)
    assert t1 == t2
    assert np.abs(a1 - a3).mean() > 1e-3
    import json
    json.dumps(t1)                           # truth is JSON-serialisable
    assert 0.0 <= a1.min() and a1.max() <= 1.0


@pytest.mark.parametrize("seed", range(6))
def test_skin_colour_is_skin_like(region_map, seed):
    albedo, truth = sa.skin_albedo(region_map, REGION_NAMES, seed)
    r, g, b = srgb(albedo[mask(region_map, "skin")].mean(0))
    assert r > g > b, (seed, truth["melanin"], (r, g, b))
    hue = colorsys.rgb_to_hsv(r, g, b)[0] * 360
    assert 5 <= hue <= 45, hue


def test_light_subject_brighter_than_dark(region_map):
    skin = mask(region_map, "skin")
    light, _ = sa.skin_albedo(region_map, REGION_NAMES, 3, {"melanin": 0.015})
    dark, tr = sa.skin_albedo(region_map, REGION_NAMES, 3, {"melanin": 0.35})
    assert tr["melanin"] == pytest.approx(0.35)
    assert luminance(light[skin]).mean() > 2.5 * luminance(dark[skin]).mean()


def test_lips_redder_than_skin(region_map):
    for seed in range(4):
        albedo, _ = sa.skin_albedo(region_map, REGION_NAMES, seed)
        lip = albedo[mask(region_map, "upper_lip", "lower_lip")].mean(0)
        skin = albedo[mask(region_map, "skin")].mean(0)
        assert lip[0] / lip[1] > 1.1 * skin[0] / skin[1]


def test_moles_dark_and_where_truth_says(region_map_512):
    rm = region_map_512
    h, w = rm.shape
    rr, cc = np.mgrid[:h, :w]
    for seed in range(5):
        albedo, truth = sa.skin_albedo(rm, REGION_NAMES, seed)
        assert 2 <= len(truth["moles"]) <= 4
        lum = luminance(albedo)
        for m in truth["moles"]:
            row, col = (1 - m["v"]) * h - 0.5, m["u"] * w - 0.5
            assert REGION_NAMES[rm[int(round(row)), int(round(col))]] == "skin"
            rad = m["radius_uv"] * w
            d = np.hypot(rr - row, cc - col)
            core = lum[d <= max(0.6 * rad, 0.75)].mean()
            ring = np.median(lum[(d > 2.5 * rad) & (d < 3.5 * rad)])
            assert core < 0.6 * ring, (seed, m, core, ring)


def test_features_follow_regions(region_map):
    albedo, truth = sa.skin_albedo(region_map, REGION_NAMES, 1, {"bald": False})
    lum = luminance(albedo)
    skin = lum[mask(region_map, "skin")].mean()
    assert lum[mask(region_map, "scalp")].mean() < 0.5 * skin          # hair
    assert lum[mask(region_map, "brow_left")].mean() < 0.8 * skin       # brow strokes
    assert lum[mask(region_map, "mouth_interior")].mean() < 0.5 * skin
    assert [i["eye"] for i in truth["iris"]] == ["eye_left", "eye_right"]
    for iris in truth["iris"]:               # pupil dark, sclera light
        r, c = int((1 - iris["v"]) * 256), int(iris["u"] * 256)
        assert lum[r, c] < 0.05
        assert lum[mask(region_map, iris["eye"])].mean() > skin


def test_stubble_only_when_drawn(region_map):
    zone = sa._lower_face(mask(region_map, "upper_lip", "lower_lip"),
                          mask(region_map, "skin", "nose"), 256)
    with_s, t1 = sa.skin_albedo(region_map, REGION_NAMES, 2, {"stubble": True})
    without, t0 = sa.skin_albedo(region_map, REGION_NAMES, 2, {"stubble": False})
    assert t1["stubble"] and not t0["stubble"]
    assert luminance(with_s[zone]).mean() < 0.97 * luminance(without[zone]).mean()
    far = ~sa._soften(zone, 0.01 * 256).astype(bool) & (sa._soften(zone, 3.0) == 0)
    np.testing.assert_array_equal(with_s[far], without[far])


def test_missing_regions_are_fine():
    mesh, reg = tiny_mesh({"skin": (0.0, 0.0, 1.0, 1.0)})
    rm = sa.rasterize_uv_regions(mesh, reg, 64)
    albedo, truth = sa.skin_albedo(rm, REGION_NAMES, 0)
    assert np.isfinite(albedo).all() and truth["iris"] == []


def test_bad_input():
    rm = np.zeros((8, 8), np.int16)
    with pytest.raises(InputError, match="unknown params"):
        sa.skin_albedo(rm, REGION_NAMES, 0, {"melanine": 0.1})
    with pytest.raises(InputError, match="integer"):
        sa.skin_albedo(rm.astype(np.float32), REGION_NAMES, 0)
    with pytest.raises(InputError, match="region map"):
        sa.skin_albedo(np.zeros((0, 4), np.int16), REGION_NAMES, 0)
    with pytest.raises(InputError, match="hair_colour"):
        sa.skin_albedo(rm, REGION_NAMES, 0, {"hair_colour": "purple"})


def test_smooth_noise_unit_variance_and_smooth():
    rng = np.random.Generator(np.random.PCG64(0))
    n = sa.smooth_noise((128, 160), 8.0, rng)
    assert n.shape == (128, 160) and n.dtype == np.float32
    assert abs(n.mean()) < 1e-4 and abs(n.std() - 1) < 1e-3
    assert np.abs(np.diff(n, axis=1)).mean() < 0.3       # neighbours correlated


# --- phone camera ------------------------------------------------------------------------

@pytest.fixture(scope="module")
def scene(region_map):
    albedo, _ = sa.skin_albedo(region_map, REGION_NAMES, 4)
    return 0.8 * albedo                     # a lit albedo stands in for a render


def test_phone_photo_deterministic(scene):
    a, pa = pc.phone_photo(scene, 11)
    b, pb = pc.phone_photo(scene, 11)
    c, _ = pc.phone_photo(scene, 12)
    assert a.dtype == np.uint8 and a.shape == scene.shape
    assert pc.encode_jpeg(a) == pc.encode_jpeg(b) and pa == pb
    assert not np.array_equal(a, c)
    import json
    json.dumps(pa)


def test_phone_photo_brightness_and_noise(scene):
    img, p = pc.phone_photo(scene, 5)
    reference = srgb(scene).mean() * 255
    assert abs(img.mean() - reference) < 0.15 * reference
    clean = pc.quantise(pc.tone_curve(pc.blur_optics(pc.expose(scene, p), p), p))
    diff = img.astype(np.int16) - clean
    assert np.abs(diff).mean() > 0.3           # noise present
    assert abs(diff.mean()) < 1.0              # and roughly zero-mean
    assert 0.95 <= min(p["wb_gains"]) and max(p["wb_gains"]) <= 1.05
    assert 0.5 <= p["blur_sigma_px"] <= 0.8


def test_noise_is_signal_dependent():
    x = np.concatenate([np.full((64, 64, 3), 0.05, np.float32),
                        np.full((64, 64, 3), 0.6, np.float32)], axis=1)
    p = pc.draw_camera_params(0, {"blur_sigma_px": 0.0})
    rng = np.random.Generator(np.random.PCG64(0))
    y = pc.add_sensor_noise(pc.expose(x, p), p, rng)
    assert y[:, 64:].std() > 2 * y[:, :64].std()


def test_jpeg_round_trip(scene):
    img, _ = pc.phone_photo(scene, 3)
    data = pc.encode_jpeg(img, quality=92)
    assert data[:2] == b"\xff\xd8"
    back = pc.decode_jpeg(data)
    assert back.shape == img.shape and back.dtype == np.uint8
    assert np.abs(back.astype(np.int16) - img).mean() < 6.0   # and channels not swapped
    red = np.zeros((16, 16, 3), np.uint8)
    red[..., 0] = 220
    assert pc.decode_jpeg(pc.encode_jpeg(red))[..., 0].mean() > 200


def test_phone_bad_input():
    with pytest.raises(InputError, match=r"\(H, W, 3\)"):
        pc.phone_photo(np.zeros((4, 4), np.float32), 0)
    with pytest.raises(InputError, match="float"):
        pc.phone_photo(np.zeros((4, 4, 3), np.uint8), 0)
    with pytest.raises(InputError, match="unknown params"):
        pc.phone_photo(np.zeros((4, 4, 3), np.float32), 0, {"iso": 100})
    with pytest.raises(InputError, match="uint8"):
        pc.encode_jpeg(np.zeros((4, 4, 3), np.float32))
    with pytest.raises(InputError, match="not a decodable"):
        pc.decode_jpeg(b"garbage")
