"""Procedural, biophysically based skin albedo for synthetic subjects with exact truth.

The synthetic ground-truth generator needs an albedo texture whose colour comes from a
physical model (so skin tones span light to dark plausibly) and which carries identity
detail (moles, freckles, brows, stubble, pores) at known UV positions.

Pipeline (all in the UV texture space of a :class:`~mitsuface.types.Mesh`):

1. :func:`rasterize_uv_regions` — per-texel region label from the per-face ``region``.
2. Chromophore maps — per-texel epidermal melanin volume fraction ``f_mel`` and dermal blood
   volume fraction ``f_blood`` (subject means × smooth seeded noise, plus freckles, moles and
   lips).
3. Spectral model — a two-layer skin model evaluated at 380–780 nm / 10 nm:

   * epidermis (thickness ``d_epi``): μa_epi(λ) = f_mel·μa_mel(λ) + (1 − f_mel)·μa_base(λ),
     μa_mel(λ) = 6.6e11·λ^-3.33 cm⁻¹ ≈ 68 mm⁻¹·(λ/500 nm)^-3.33 (melanosome interior),
     μa_base(λ) = 0.0244 + 8.53·exp(−(λ − 154)/66.2) cm⁻¹ (bloodless tissue);
   * dermis: μa_derm = f_blood·μa_blood + (1 − f_blood)·μa_base with
     μa_blood = ln(10)·(S·ε_HbO2 + (1 − S)·ε_Hb)·(150 g/L)/(64 500 g/mol), ε from Prahl's
     tabulation; reduced scattering μs'(λ) = 4.53 mm⁻¹·(λ/500 nm)^-1.292;
   * dermal diffuse reflectance R_d = exp(−7.8/√(3(1 + μs'/μa_derm))) (diffusion
     approximation fit, Jacques 1998), total diffuse reflectance
     R = r_sc + (1 − r_sc)·exp(−2·μa_epi·d_epi)·R_d (double pass through the epidermis, plus a
     small spectrally flat back-scatter r_sc from the stratum corneum above the melanin).

   Sources: S. L. Jacques, "Optical properties of biological tissues: a review",
   Phys. Med. Biol. 58 (2013) R37; S. L. Jacques, "Skin optics", Oregon Medical Laser Center
   News (1998); S. Prahl, "Tabulated molar extinction coefficient for hemoglobin in water"
   (omlc.org/spectra/hemoglobin/summary.html, data of W. B. Gratzer and N. Kollias).
4. Colour — the reflectance spectra are integrated with colour-science (CIE 1931 2° observer,
   illuminant D65, Y of the perfect diffuser = 1) and converted to **linear** sRGB; this is
   done once on a (melanin, blood) lookup grid and bilinearly interpolated per texel.
5. Non-skin parts are painted on top: brow hair strokes, scalp hair, stubble, eyes (sclera,
   iris, pupil), mouth interior.

Texture convention (see :mod:`mitsuface.types`): (H, W, 3) float32 linear RGB, top row first,
texel (row, col) ↔ (u, v) = ((col + 0.5)/W, 1 − (row + 0.5)/H).
"""
from __future__ import annotations

import functools
import warnings

import cv2
import numpy as np

from mitsuface.errors import InputError
from mitsuface.types import Mesh

# --------------------------------------------------------------------------------------------
# Spectral data
# --------------------------------------------------------------------------------------------

#: Wavelengths of the spectral model, nm.
WAVELENGTHS = np.arange(380.0, 781.0, 10.0)

#: Molar extinction coefficients (cm⁻¹/M) of oxy- and deoxy-haemoglobin at WAVELENGTHS,
#: sampled every 10 nm from S. Prahl's tabulation (OMLC, data of Gratzer and Kollias).
EPS_HBO2 = np.array([
    109564, 167748, 266232, 466840, 480360, 246072, 102580, 62816, 44480, 33209.2,
    26629.2, 23684.4, 20932.8, 20035.2, 24202.4, 39956.8, 53236, 43016, 32613.2, 44496,
    50104, 14400.8, 3200, 1506, 942, 610, 442, 368, 319.6, 294,
    277.6, 276, 290, 314, 348, 390, 446, 518, 586, 650,
    710,
], np.float64)
EPS_HB = np.array([
    145232, 167780, 223296, 303956, 407560, 528600, 413280, 103292, 23388.8, 16156.4,
    14550, 16684, 20862, 25773.6, 31589.6, 39036.4, 46592, 53412, 53788, 45072,
    37020, 28324.4, 14677.2, 9443.6, 6509.6, 5148.8, 4345.2, 3750.12, 3226.56, 2795.12,
    2407.92, 2051.96, 1794.28, 1540.48, 1325.88, 1102.2, 1115.88, 1405.24, 1548.52, 1311.88,
    1075.44,
], np.float64)

#: Model constants (see the module docstring for the sources).
HB_GRAMS_PER_LITRE = 150.0        # haemoglobin concentration in whole blood, g/L
HB_GRAMS_PER_MOLE = 64500.0
OXYGEN_SATURATION = 0.75          # S, mixed arterial/venous dermal blood
EPIDERMIS_MM = 0.06               # d_epi, mm
STRATUM_CORNEUM_R = 0.025         # r_sc, diffuse back-scatter above the melanin layer

#: Range of the (melanin, blood) lookup grid; per-texel values are clipped to it.
MELANIN_RANGE = (0.005, 0.60)     # epidermal melanosome volume fraction
BLOOD_RANGE = (0.001, 0.15)       # dermal blood volume fraction
LUT_SIZE = 64

#: Range of subject-level means drawn per seed (light to dark skin; Jacques 2013 quotes
#: 1–3 % melanosomes for light, 11–16 % for medium and 18–43 % for dark skin).
SUBJECT_MELANIN = (0.012, 0.42)
SUBJECT_BLOOD = (0.0025, 0.008)

#: Named colours, linear RGB albedo.
HAIR_COLOURS = {
    "black": (0.018, 0.014, 0.012),
    "dark_brown": (0.040, 0.026, 0.018),
    "brown": (0.085, 0.052, 0.032),
    "auburn": (0.140, 0.055, 0.028),
    "blond": (0.300, 0.210, 0.120),
    "grey": (0.260, 0.250, 0.240),
}
EYE_COLOURS = {
    "brown": (0.090, 0.045, 0.020),
    "hazel": (0.160, 0.110, 0.045),
    "green": (0.090, 0.140, 0.070),
    "blue": (0.080, 0.140, 0.240),
    "grey": (0.160, 0.170, 0.180),
}
SCLERA_RGB = (0.62, 0.57, 0.53)
PUPIL_RGB = (0.010, 0.010, 0.010)
MOUTH_RGB = (0.16, 0.035, 0.035)

#: Keys ``params`` may override in :func:`skin_albedo`.
PARAM_KEYS = ("melanin", "blood", "n_moles", "n_freckles", "male_like", "stubble", "bald",
              "hair_colour", "eye_colour")


# --------------------------------------------------------------------------------------------
# UV rasterisation
# --------------------------------------------------------------------------------------------

def uv_face_index(mesh: Mesh, size: int) -> np.ndarray:
    """Index of the face covering each texel centre of a ``size × size`` texture.

    mesh: :class:`Mesh` with per-corner UVs (OBJ convention, origin bottom-left).
    Returns (size, size) int32, top row first; -1 where no UV triangle covers the texel
    centre. Where UV triangles overlap, the highest face index wins.
    """
    size = int(size)
    if size <= 0:
        raise InputError(f"uv_face_index(): size must be positive, got {size}")
    from mitsuface.uv_raster import texel_candidates, uv_triangles
    out = np.full((size, size), -1, np.int32)
    x, y, area = uv_triangles(mesh, size)
    # Chunks come in face order, so the highest face index wins deterministically.
    for face, rows, cols, w in texel_candidates(x, y, area, size):
        inside = (w >= -1e-9).all(1)
        out[rows[inside], cols[inside]] = face[inside]
    return out


def rasterize_uv_regions(mesh: Mesh, region: np.ndarray, size: int) -> np.ndarray:
    """Per-texel region label: each face's UV triangle filled with ``region[face]``.

    mesh:   :class:`Mesh` with per-corner UVs.
    region: (F,) int, label per face (index into ``region_names``).
    Returns (size, size) int16, top row first, -1 where no face covers the texel centre.
    """
    region = np.asarray(region)
    if region.shape != (mesh.n_faces,):
        raise InputError(f"rasterize_uv_regions(): expected ({mesh.n_faces},) region labels, "
                         f"got {region.shape}")
    index = uv_face_index(mesh, size)
    out = np.full(index.shape, -1, np.int16)
    hit = index >= 0
    out[hit] = region[index[hit]].astype(np.int16)
    return out


# --------------------------------------------------------------------------------------------
# Noise
# --------------------------------------------------------------------------------------------

def smooth_noise(shape, scale_px: float, rng: np.random.Generator) -> np.ndarray:
    """Zero-mean, unit-variance Gaussian-filtered white noise.

    shape:    (H, W) of the result.
    scale_px: σ of the Gaussian filter in output pixels (feature size); ≤ 0.3 gives white noise.
    Returns (H, W) float32. Large scales are synthesised on a coarser grid and upsampled
    (bicubic), so the cost does not grow with ``scale_px``.
    """
    h, w = int(shape[0]), int(shape[1])
    if scale_px <= 0.3:
        return rng.standard_normal((h, w)).astype(np.float32)
    factor = max(1.0, scale_px / 3.0)
    sh, sw = max(4, int(np.ceil(h / factor)) + 4), max(4, int(np.ceil(w / factor)) + 4)
    n = rng.standard_normal((sh, sw)).astype(np.float32)
    sigma = scale_px / factor
    n = cv2.GaussianBlur(n, (0, 0), sigmaX=sigma, sigmaY=sigma, borderType=cv2.BORDER_REFLECT)
    if factor > 1.0:
        n = cv2.resize(n, (int(round(sw * factor)), int(round(sh * factor))),
                       interpolation=cv2.INTER_CUBIC)
    n = n[:h, :w]
    std = float(n.std())
    return ((n - n.mean()) / (std if std > 0 else 1.0)).astype(np.float32)


def _stream(seed: int, key: int) -> np.random.Generator:
    """Independent generator per (seed, feature) so features do not perturb each other."""
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence([int(seed), int(key)])))


# --------------------------------------------------------------------------------------------
# Spectral model → colour lookup table
# --------------------------------------------------------------------------------------------

def skin_reflectance(f_mel, f_blood) -> np.ndarray:
    """Diffuse reflectance spectrum of the two-layer skin model (module docstring, step 3).

    f_mel:   (...) epidermal melanosome volume fraction, 0–1.
    f_blood: (...) dermal blood volume fraction, 0–1.
    Returns (..., 41) float64 reflectance at :data:`WAVELENGTHS`.
    """
    lam = WAVELENGTHS
    f_mel = np.asarray(f_mel, np.float64)[..., None]
    f_blood = np.asarray(f_blood, np.float64)[..., None]
    mu_mel = 6.6e11 * lam ** -3.33 / 10.0                          # mm⁻¹
    mu_base = (0.0244 + 8.53 * np.exp(-(lam - 154.0) / 66.2)) / 10.0
    eps = OXYGEN_SATURATION * EPS_HBO2 + (1.0 - OXYGEN_SATURATION) * EPS_HB
    mu_blood = np.log(10.0) * eps * HB_GRAMS_PER_LITRE / HB_GRAMS_PER_MOLE / 10.0
    mus_red = 4.53 * (lam / 500.0) ** -1.292
    mu_epi = f_mel * mu_mel + (1.0 - f_mel) * mu_base
    mu_derm = f_blood * mu_blood + (1.0 - f_blood) * mu_base
    r_derm = np.exp(-7.8 / np.sqrt(3.0 * (1.0 + mus_red / mu_derm)))
    r_body = np.exp(-2.0 * mu_epi * EPIDERMIS_MM) * r_derm
    return STRATUM_CORNEUM_R + (1.0 - STRATUM_CORNEUM_R) * r_body


def reflectance_to_linear_srgb(reflectance: np.ndarray) -> np.ndarray:
    """(..., 41) reflectance at :data:`WAVELENGTHS` → (..., 3) float64 linear sRGB.

    CIE 1931 2° observer, illuminant D65, normalised so the perfect diffuser has Y = 1
    (i.e. maps to linear sRGB (1, 1, 1)); no gamma.
    """
    colour = _colour()
    shape = colour.SpectralShape(380, 780, 10)
    cmfs = colour.MSDS_CMFS["CIE 1931 2 Degree Standard Observer"].copy().align(shape)
    d65 = colour.SDS_ILLUMINANTS["D65"].copy().align(shape)
    flat = np.asarray(reflectance, np.float64).reshape(-1, len(WAVELENGTHS))
    xyz = colour.sd_to_XYZ(flat, cmfs=cmfs, illuminant=d65, method="Integration",
                           shape=shape) / 100.0
    srgb = colour.models.RGB_COLOURSPACE_sRGB
    rgb = colour.XYZ_to_RGB(xyz, srgb, illuminant=srgb.whitepoint,
                            chromatic_adaptation_transform=None, apply_cctf_encoding=False)
    return np.asarray(rgb, np.float64).reshape(*np.shape(reflectance)[:-1], 3)


def _colour():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")           # colour warns that matplotlib is absent
        import colour
    return colour


def _lut_axes():
    m = np.geomspace(*MELANIN_RANGE, LUT_SIZE)
    b = np.geomspace(*BLOOD_RANGE, LUT_SIZE)
    return m, b


@functools.lru_cache(maxsize=1)
def skin_colour_lut() -> np.ndarray:
    """(LUT_SIZE, LUT_SIZE, 3) float32 linear sRGB over log-spaced (melanin, blood) axes."""
    m, b = _lut_axes()
    refl = skin_reflectance(m[:, None], b[None, :])
    lut = reflectance_to_linear_srgb(refl).astype(np.float32)
    lut.setflags(write=False)
    return lut


def chromophores_to_rgb(f_mel: np.ndarray, f_blood: np.ndarray) -> np.ndarray:
    """Bilinear lookup of linear sRGB for per-texel (melanin, blood) fractions.

    f_mel, f_blood: (H, W) volume fractions (clipped to MELANIN_RANGE / BLOOD_RANGE).
    Returns (H, W, 3) float32 linear sRGB.
    """
    lut = skin_colour_lut()
    n = LUT_SIZE - 1

    def coord(f, lo_hi):
        lo, hi = np.log(lo_hi[0]), np.log(lo_hi[1])
        t = (np.log(np.clip(f, *lo_hi)) - lo) / (hi - lo) * n
        i = np.minimum(t.astype(np.int32), n - 1)
        return i, (t - i).astype(np.float32)[..., None]

    im, tm = coord(np.asarray(f_mel, np.float32), MELANIN_RANGE)
    ib, tb = coord(np.asarray(f_blood, np.float32), BLOOD_RANGE)
    c00, c01 = lut[im, ib], lut[im, ib + 1]
    c10, c11 = lut[im + 1, ib], lut[im + 1, ib + 1]
    top = c00 + (c01 - c00) * tb
    bot = c10 + (c11 - c10) * tb
    return (top + (bot - top) * tm).astype(np.float32)


# --------------------------------------------------------------------------------------------
# The albedo
# --------------------------------------------------------------------------------------------

def skin_albedo(region_map: np.ndarray, region_names: tuple, seed: int, params=None):
    """Procedural albedo of one synthetic subject.

    region_map:   (H, W) int region label per texel (index into ``region_names``, -1 = none),
                  e.g. from :func:`rasterize_uv_regions`.
    region_names: names of the labels (see :data:`mitsuface.types.REGION_NAMES`); regions
                  that are absent simply get no feature.
    seed:         subject seed; same seed → identical texture and truth.
    params:       optional overrides of the subject draw, keys in :data:`PARAM_KEYS`
                  (``melanin``/``blood``: subject mean volume fractions; ``n_moles``;
                  ``n_freckles``; ``male_like``/``stubble``/``bald``: bools;
                  ``hair_colour``/``eye_colour``: names in HAIR_COLOURS/EYE_COLOURS).

    Returns ``(albedo, truth)``: (H, W, 3) float32 linear RGB in [0, 1], top row first, and a
    JSON-serialisable dict (subject means, moles with UV centre/radius, flags, colours).
    Texels outside every face get skin (a gutter against seam bleeding).
    """
    region_map = np.asarray(region_map)
    if region_map.ndim != 2 or region_map.size == 0:
        raise InputError(f"skin_albedo(): expected a non-empty (H, W) region map, "
                         f"got {region_map.shape}")
    if not np.issubdtype(region_map.dtype, np.integer):
        raise InputError(f"skin_albedo(): region map must be integer, got {region_map.dtype}")
    if region_map.max() >= len(region_names):
        raise InputError(f"skin_albedo(): label {int(region_map.max())} has no name "
                         f"({len(region_names)} region names)")
    params = dict(params or {})
    unknown = sorted(set(params) - set(PARAM_KEYS))
    if unknown:
        raise InputError(f"skin_albedo(): unknown params {unknown}; known: {', '.join(PARAM_KEYS)}")

    h, w = region_map.shape
    px = float(min(h, w))                       # pixels per UV unit, for feature sizes
    names = tuple(region_names)

    def mask(*which):
        ids = [names.index(n) for n in which if n in names]
        return np.isin(region_map, ids) if ids else np.zeros((h, w), bool)

    subject = _draw_subject(seed, params)
    truth = {"seed": int(seed), "model": "two-layer melanin/haemoglobin (Jacques 2013; "
             "Prahl Hb extinction), CIE 1931 2deg, D65, linear sRGB",
             **{k: v for k, v in subject.items() if k not in ("hair_rgb", "eye_rgb")},
             "hair_rgb": list(subject["hair_rgb"]), "eye_rgb": list(subject["eye_rgb"]),
             "oxygen_saturation": OXYGEN_SATURATION, "epidermis_mm": EPIDERMIS_MM}

    # --- chromophore maps -------------------------------------------------------------
    rng = _stream(seed, 1)
    log_mel = (0.18 * smooth_noise((h, w), 0.06 * px, rng)
               + 0.08 * smooth_noise((h, w), 0.012 * px, rng))
    log_blood = (0.25 * smooth_noise((h, w), 0.05 * px, rng)
                 + 0.10 * smooth_noise((h, w), 0.008 * px, rng))
    f_mel = subject["melanin"] * np.exp(log_mel)
    f_blood = subject["blood"] * np.exp(log_blood)

    lips = mask("upper_lip", "lower_lip")
    soft_lips = _soften(lips, 0.004 * px)
    f_blood *= 1.0 + 2.2 * soft_lips
    f_mel *= 1.0 - 0.45 * soft_lips
    f_blood *= 1.0 + 0.35 * _soften(mask("nose", "ears"), 0.01 * px)

    skin_like = mask("skin", "nose", "neck", "ears")
    face_skin = mask("skin", "nose")
    f_mel *= 1.0 + _freckles(seed, face_skin, subject["n_freckles"], px)
    f_mel *= 1.0 + 0.15 * _pores(seed, (h, w), skin_like, px)

    moles = _place_moles(seed, mask("skin"), subject["n_moles"], px)
    mole_cover = np.zeros((h, w), np.float32)
    for m in moles:
        mole_cover = np.maximum(mole_cover, _disc((h, w), m, px))
    f_mel = f_mel * (1.0 + 12.0 * mole_cover)
    truth["moles"] = moles
    truth["n_moles"] = len(moles)

    albedo = chromophores_to_rgb(f_mel, f_blood)
    # Naevi also hold melanin in the dermis, below the modelled epidermis: extra darkening.
    albedo *= (1.0 - 0.5 * mole_cover)[..., None]

    # --- non-skin parts ---------------------------------------------------------------
    hair = np.asarray(subject["hair_rgb"], np.float32)
    fine = 1.0 + 0.04 * smooth_noise((h, w), 0.6, _stream(seed, 2))
    brows = mask("brow_left", "brow_right")
    if brows.any():
        cover = _hair_strokes(seed, brows, px) * _soften(brows, 0.003 * px)
        albedo = _over(albedo, hair, 0.92 * cover)
    scalp = mask("scalp")
    if scalp.any() and not subject["bald"]:
        rng = _stream(seed, 3)
        strands = np.exp(0.25 * _strand_noise((h, w), px, rng))[..., None]
        albedo = np.where(scalp[..., None], hair * strands, albedo)
    if subject["stubble"]:
        zone = _lower_face(lips, face_skin, px)
        if zone.any():
            dots = _stubble(seed, zone, px)
            albedo = _over(albedo, hair, 0.75 * dots)
        else:
            truth["stubble"] = False
    truth["iris"] = []
    for side in ("eye_left", "eye_right"):
        eye = mask(side)
        if eye.any():
            albedo, iris = _paint_eye(albedo, eye, subject["eye_rgb"], seed, px)
            truth["iris"].append({"eye": side, **iris})
    mouth = mask("mouth_interior")
    if mouth.any():
        shade = np.exp(0.2 * smooth_noise((h, w), 0.01 * px, _stream(seed, 4)))[..., None]
        albedo = np.where(mouth[..., None], np.float32(MOUTH_RGB) * shade, albedo)

    albedo = np.clip(albedo * fine[..., None], 0.0, 1.0).astype(np.float32)
    for key, m in (("skin_mean_rgb", face_skin), ("lip_mean_rgb", lips)):
        truth[key] = [float(x) for x in albedo[m].mean(0)] if m.any() else None
    return albedo, truth


def _draw_subject(seed: int, params: dict) -> dict:
    """Subject-level parameters (drawn from their own stream, independent of texture size)."""
    rng = _stream(seed, 0)
    lo, hi = np.log(SUBJECT_MELANIN)
    melanin = float(np.exp(rng.uniform(lo, hi)))
    blood = float(rng.uniform(*SUBJECT_BLOOD))
    n_moles = int(rng.integers(2, 5))
    freckle_draw, freckle_count = rng.uniform(), rng.uniform()
    male_like = bool(rng.uniform() < 0.5)
    stubble_draw = rng.uniform()
    bald_draw = rng.uniform()
    hair_draw = rng.uniform()
    eye_draw = rng.uniform()
    s = {"melanin": melanin, "blood": blood, "n_moles": n_moles, "male_like": male_like}
    s.update({k: params[k] for k in ("melanin", "blood", "n_moles", "male_like") if k in params})
    s["melanin"] = float(np.clip(s["melanin"], *MELANIN_RANGE))
    # Ephelides are common in light skin and rare in dark skin.
    p_freckly = 0.45 if s["melanin"] < 0.04 else 0.2 if s["melanin"] < 0.1 else 0.03
    many = freckle_draw < p_freckly
    s["n_freckles"] = int(params.get("n_freckles", (150 + 550 * freckle_count) if many
                                     else 40 * freckle_count))
    s["blood"] = float(np.clip(s["blood"], *BLOOD_RANGE))
    s["n_moles"], s["n_freckles"] = int(s["n_moles"]), int(s["n_freckles"])
    s["male_like"] = bool(s["male_like"])
    s["stubble"] = bool(params.get("stubble", s["male_like"] and stubble_draw < 0.6))
    s["bald"] = bool(params.get("bald", s["male_like"] and bald_draw < 0.15))
    dark = s["melanin"] > 0.1
    hair_p = ({"black": .55, "dark_brown": .35, "brown": .10} if dark else
              {"black": .15, "dark_brown": .30, "brown": .25, "auburn": .08, "blond": .15,
               "grey": .07})
    eye_p = ({"brown": .9, "hazel": .1} if dark else
             {"brown": .40, "hazel": .15, "green": .10, "blue": .25, "grey": .10})
    s["hair_colour"] = params.get("hair_colour", _pick(hair_p, hair_draw))
    s["eye_colour"] = params.get("eye_colour", _pick(eye_p, eye_draw))
    for key, table in (("hair_colour", HAIR_COLOURS), ("eye_colour", EYE_COLOURS)):
        if s[key] not in table:
            raise InputError(f"skin_albedo(): unknown {key} {s[key]!r}; known: {', '.join(table)}")
    s["hair_rgb"] = tuple(float(x) for x in HAIR_COLOURS[s["hair_colour"]])
    s["eye_rgb"] = tuple(float(x) for x in EYE_COLOURS[s["eye_colour"]])
    return s


def _pick(probs: dict, u: float) -> str:
    keys = list(probs)
    edges = np.cumsum([probs[k] for k in keys])
    return keys[min(int(np.searchsorted(edges, u * edges[-1], side="right")), len(keys) - 1)]


def _soften(m: np.ndarray, sigma_px: float) -> np.ndarray:
    """Boolean mask → (H, W) float32 in [0, 1], blurred by σ = sigma_px (≥ 0.5 px)."""
    s = max(0.5, float(sigma_px))
    return cv2.GaussianBlur(m.astype(np.float32), (0, 0), sigmaX=s, sigmaY=s)


def _over(base: np.ndarray, colour, alpha: np.ndarray) -> np.ndarray:
    a = np.clip(alpha, 0.0, 1.0)[..., None]
    return base * (1.0 - a) + np.asarray(colour, np.float32) * a


def _splat(shape, rows, cols, amps, sigma_px: float) -> np.ndarray:
    """Sum of Gaussian spots of σ = sigma_px, peak ≈ amps, at integer texels."""
    img = np.zeros(shape, np.float32)
    np.add.at(img, (rows, cols), amps.astype(np.float32))
    s = max(0.4, float(sigma_px))
    return cv2.GaussianBlur(img, (0, 0), sigmaX=s, sigmaY=s) * np.float32(2 * np.pi * s * s)


def _random_texels(rng, m: np.ndarray, n: int):
    r, c = np.nonzero(m)
    if n <= 0 or len(r) == 0:
        return r[:0], c[:0]
    pick = rng.integers(0, len(r), n)
    return r[pick], c[pick]


def _freckles(seed, m, n, px) -> np.ndarray:
    """Melanin multiplier increment of ``n`` freckles (spots 0.7–2 mm-ish) in mask ``m``."""
    rng = _stream(seed, 10)
    out = np.zeros(m.shape, np.float32)
    for sigma_uv, share in ((0.0012, 0.5), (0.0022, 0.35), (0.0035, 0.15)):
        k = int(round(n * share))
        r, c = _random_texels(rng, m, k)
        amps = rng.uniform(0.4, 1.5, len(r))
        out += _splat(m.shape, r, c, amps, sigma_px=sigma_uv * px)
    return out


def _pores(seed, shape, m, px) -> np.ndarray:
    """Zero-mean-ish fine texture: tiny dark pores plus white noise, inside mask ``m``."""
    rng = _stream(seed, 11)
    per_uv_area = 4000.0                       # pores per unit UV area (~0.004 per texel at 1024²)
    n = int(per_uv_area * m.sum() / px ** 2)
    r, c = _random_texels(rng, m, n)
    pores = _splat(shape, r, c, rng.uniform(0.5, 1.0, len(r)), sigma_px=0.0006 * px)
    grain = smooth_noise(shape, 0.5, rng) * 0.5
    return (pores + grain) * m


def _place_moles(seed, skin: np.ndarray, n: int, px: float) -> list:
    """``n`` moles at random skin texels whose 3-radius neighbourhood is skin.

    Returns a list of {"u", "v", "radius_uv", "row", "col"} (u, v in the OBJ convention).
    """
    rng = _stream(seed, 12)
    h, w = skin.shape
    radii = rng.uniform(0.0035, 0.007, max(n, 0))
    out = []
    for rad in radii:
        k = max(1, int(np.ceil(3.5 * rad * px)))
        safe = cv2.erode(skin.astype(np.uint8), np.ones((2 * k + 1, 2 * k + 1), np.uint8),
                         borderType=cv2.BORDER_CONSTANT, borderValue=0).astype(bool)
        for prev in out:                         # keep moles apart from each other
            rr, cc = np.ogrid[:h, :w]
            far = (rr - prev["row"]) ** 2 + (cc - prev["col"]) ** 2 > (8 * k) ** 2
            safe &= far
        if not safe.any():
            safe = skin
        r, c = _random_texels(rng, safe, 1)
        if len(r) == 0:
            break
        row, col = int(r[0]), int(c[0])
        out.append({"u": (col + 0.5) / w, "v": 1.0 - (row + 0.5) / h,
                    "radius_uv": float(rad), "row": row, "col": col})
    return out


def _disc(shape, mole: dict, px: float) -> np.ndarray:
    """Soft disc of the mole's radius (1 inside, smooth 1-texel edge)."""
    h, w = shape
    rad = mole["radius_uv"] * px
    k = int(np.ceil(rad + 3))
    r0, r1 = max(0, mole["row"] - k), min(h, mole["row"] + k + 1)
    c0, c1 = max(0, mole["col"] - k), min(w, mole["col"] + k + 1)
    out = np.zeros(shape, np.float32)
    rr, cc = np.mgrid[r0:r1, c0:c1]
    d = np.hypot(rr - mole["row"], cc - mole["col"])
    out[r0:r1, c0:c1] = np.clip(rad + 0.5 - d, 0.0, 1.0)
    return out


def _hair_strokes(seed, m: np.ndarray, px: float) -> np.ndarray:
    """Coverage (H, W) float32 of short anti-aliased dark strokes (brow hairs) in mask ``m``.

    Strokes run along the long axis of each connected brow island (from its second moments),
    with a per-hair spread, so they follow the brow whatever the UV layout's orientation.
    """
    rng = _stream(seed, 20)
    canvas = np.zeros(m.shape, np.uint8)
    n_comp, labels = cv2.connectedComponents(m.astype(np.uint8), connectivity=8)
    axis = np.zeros(n_comp)
    for k in range(1, n_comp):
        mo = cv2.moments((labels == k).astype(np.uint8), binaryImage=True)
        axis[k] = -0.5 * np.arctan2(2.0 * mo["mu11"], mo["mu20"] - mo["mu02"])  # y up
    n = int(np.clip(m.sum() / max(1.0, (0.004 * px) ** 2) * 2.5, 50, 4000))
    r, c = _random_texels(rng, m, n)
    length = rng.uniform(0.006, 0.014, len(r)) * px
    angle = axis[labels[r, c]] + rng.normal(0.0, 0.3, len(r))
    thick = max(1, int(round(0.0012 * px)))
    for rr, cc, ln, an in zip(r, c, length, angle):
        p0 = (int(cc), int(rr))
        p1 = (int(round(cc + ln * np.cos(an))), int(round(rr - ln * np.sin(an))))
        cv2.line(canvas, p0, p1, 255, thick, cv2.LINE_AA)
    return canvas.astype(np.float32) / 255.0


def _strand_noise(shape, px, rng) -> np.ndarray:
    """Anisotropic (vertically streaked) noise imitating hair strands."""
    n = rng.standard_normal(shape).astype(np.float32)
    n = cv2.GaussianBlur(n, (0, 0), sigmaX=max(0.5, 0.0008 * px), sigmaY=max(1.0, 0.012 * px))
    return n / max(float(n.std()), 1e-6)


def _lower_face(lips: np.ndarray, face_skin: np.ndarray, px: float) -> np.ndarray:
    """Skin within ~0.07 UV of the lips, excluding the lips: upper lip, chin and jaw area."""
    if not lips.any():
        return np.zeros_like(lips)
    dist = cv2.distanceTransform((~lips).astype(np.uint8), cv2.DIST_L2, 5)
    return face_skin & ~lips & (dist < 0.07 * px) & (dist > 0.002 * px)


def _stubble(seed, zone: np.ndarray, px: float) -> np.ndarray:
    """Coverage of fine dark dots (≈1 texel at 1024²) at ~10 % of the zone's texels."""
    rng = _stream(seed, 21)
    n = int(0.10 * zone.sum())
    r, c = _random_texels(rng, zone, n)
    dots = _splat(zone.shape, r, c, rng.uniform(0.4, 1.0, len(r)), sigma_px=0.0005 * px)
    return np.clip(dots, 0, 1) * _soften(zone, 0.01 * px)


def _paint_eye(albedo, eye: np.ndarray, iris_rgb, seed: int, px: float):
    """Sclera over the eye region, iris + pupil centred on its largest UV island."""
    h, w = eye.shape
    out = np.where(eye[..., None], np.float32(SCLERA_RGB), albedo)
    n, labels, stats, cents = cv2.connectedComponentsWithStats(eye.astype(np.uint8), 8)
    k = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    half = 0.5 * min(stats[k, cv2.CC_STAT_WIDTH], stats[k, cv2.CC_STAT_HEIGHT])
    cx, cy = float(cents[k, 0]), float(cents[k, 1])
    r_iris = 0.42 * half
    rr, cc = np.mgrid[:h, :w]
    d = np.hypot(rr - cy, cc - cx)
    rng = _stream(seed, 30)
    ang = np.arctan2(rr - cy, cc - cx)
    spokes = 1.0 + 0.18 * np.sin(ang * 37 + rng.uniform(0, 6.3)) * np.sin(ang * 11)
    iris_a = np.clip(r_iris + 0.5 - d, 0, 1) * eye
    iris = np.float32(iris_rgb) * (spokes * (0.7 + 0.6 * d / max(r_iris, 1)))[..., None]
    out = out * (1 - iris_a[..., None]) + iris * iris_a[..., None]
    out = _over(out, PUPIL_RGB, np.clip(0.4 * r_iris + 0.5 - d, 0, 1) * eye)
    info = {"u": (cx + 0.5) / w, "v": 1.0 - (cy + 0.5) / h, "radius_uv": r_iris / px}
    return out.astype(np.float32), info
