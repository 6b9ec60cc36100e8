"""Named anatomical landmarks of a template, as vertex ids found from its regions and geometry.

These are the *truth* landmarks of synthetic subjects (a subject shares the template's
topology, so a vertex id names the same anatomical point on every subject) and the landmarks
used to rigidly pre-align a prediction of the same topology in :mod:`mitsuface.evaluate`.
They are independent of any 2-D landmark tracker (the MediaPipe correspondence is §4.1's job).

Each landmark is chosen on the neutral template by a rule over per-vertex region labels
(majority of adjacent faces) and positions (metres, +Y up, face along +Z, left = +X); "midline"
means ``|x| < 2 mm``. The rules are listed in :data:`RULES`.
"""
from __future__ import annotations

import numpy as np

from mitsuface.errors import InputError

#: Landmark names in output order, with the rule that picks each one.
RULES = {
    "nose_tip": "nose vertex with the largest z",
    "alar_left": "nose vertex with the largest x", "alar_right": "nose vertex with the smallest x",
    "subnasale": "midline vertex between nose tip and upper lip with the smallest z",
    "upper_lip_top": "midline upper-lip vertex with the largest y",
    "lower_lip_bottom": "midline lower-lip vertex with the smallest y",
    "mouth_corner_left": "lip vertex with the largest x",
    "mouth_corner_right": "lip vertex with the smallest x",
    "pogonion": "midline skin vertex 10–50 mm below the lower lip with the largest z",
    "menton": "midline skin vertex within 25 mm behind the pogonion with the smallest y",
    "brow_inner_left": "brow_left vertex with the smallest x",
    "brow_outer_left": "brow_left vertex with the largest x",
    "brow_inner_right": "brow_right vertex with the largest x",
    "brow_outer_right": "brow_right vertex with the smallest x",
    "pupil_left": "eye_left vertex with the largest z", "pupil_right": "eye_right vertex with the largest z",
    "forehead": "midline skin vertex 35–45 mm above the inner brows with the largest z",
    "ear_top_left": "ears vertex (x > 0) with the largest y",
    "ear_lobe_left": "ears vertex (x > 0) with the smallest y",
    "ear_top_right": "ears vertex (x < 0) with the largest y",
    "ear_lobe_right": "ears vertex (x < 0) with the smallest y",
}
LANDMARK_NAMES = tuple(RULES)
MIDLINE_M = 0.002


def vertex_region_labels(template) -> np.ndarray:
    """(V,) int per-vertex region id: the most frequent label of the faces around each vertex."""
    from mitsuface.evaluate import vertex_labels
    return vertex_labels(template.mesh.faces, template.region, template.mesh.n_vertices)


def anatomical_landmarks(template) -> dict:
    """``{name: vertex id}`` for every name in :data:`LANDMARK_NAMES` (see :data:`RULES`)."""
    v = template.mesh.vertices.astype(np.float64)
    lab = vertex_region_labels(template)
    rid = {n: i for i, n in enumerate(template.region_names)}
    x, y, z = v[:, 0], v[:, 1], v[:, 2]
    mid = np.abs(x) < MIDLINE_M

    def pick(mask, key, what):
        idx = np.nonzero(mask)[0]
        if idx.size == 0:
            raise InputError(f"template '{template.name}': no vertex for landmark {what}")
        return int(idx[np.argmax(key[idx])])

    def region(*names):
        return np.isin(lab, [rid[n] for n in names])

    out = {}
    nose, skin = region("nose"), region("skin")
    out["nose_tip"] = pick(nose, z, "nose_tip")
    out["alar_left"] = pick(nose, x, "alar_left")
    out["alar_right"] = pick(nose, -x, "alar_right")
    out["upper_lip_top"] = pick(region("upper_lip") & mid, y, "upper_lip_top")
    out["lower_lip_bottom"] = pick(region("lower_lip") & mid, -y, "lower_lip_bottom")
    lips = region("upper_lip", "lower_lip")
    out["mouth_corner_left"] = pick(lips, x, "mouth_corner_left")
    out["mouth_corner_right"] = pick(lips, -x, "mouth_corner_right")
    tip, ult, llb = v[out["nose_tip"]], v[out["upper_lip_top"]], v[out["lower_lip_bottom"]]
    between = mid & (y < tip[1]) & (y > ult[1]) & (z > ult[2] - 0.03) & ~region("mouth_interior")
    out["subnasale"] = pick(between, -z, "subnasale")
    chin = mid & skin & (y < llb[1] - 0.010) & (y > llb[1] - 0.050) & (z > 0)
    out["pogonion"] = pick(chin, z, "pogonion")
    pog = v[out["pogonion"]]
    out["menton"] = pick(mid & skin & (z > pog[2] - 0.025) & (y < pog[1]), -y, "menton")
    bl, br = region("brow_left"), region("brow_right")
    out["brow_inner_left"] = pick(bl, -x, "brow_inner_left")
    out["brow_outer_left"] = pick(bl, x, "brow_outer_left")
    out["brow_inner_right"] = pick(br, x, "brow_inner_right")
    out["brow_outer_right"] = pick(br, -x, "brow_outer_right")
    out["pupil_left"] = pick(region("eye_left"), z, "pupil_left")
    out["pupil_right"] = pick(region("eye_right"), z, "pupil_right")
    by = 0.5 * (v[out["brow_inner_left"], 1] + v[out["brow_inner_right"], 1])
    out["forehead"] = pick(mid & skin & (y > by + 0.035) & (y < by + 0.045), z, "forehead")
    ears = region("ears")
    out["ear_top_left"] = pick(ears & (x > 0), y, "ear_top_left")
    out["ear_lobe_left"] = pick(ears & (x > 0), -y, "ear_lobe_left")
    out["ear_top_right"] = pick(ears & (x < 0), y, "ear_top_right")
    out["ear_lobe_right"] = pick(ears & (x < 0), -y, "ear_lobe_right")
    return {n: out[n] for n in LANDMARK_NAMES}
