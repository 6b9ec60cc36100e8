"""Plain data passed between stages: small frozen dataclasses holding numpy arrays.

Conventions (fixed once for the whole project; see also :mod:`mitsuface.camera`):

* World space: metres, right-handed, **+Y up, the face looks along +Z**, origin near the head
  centre (templates are translated so the head joint's rest position is the origin).
* UVs: ``(u, v)`` in [0, 1] with the OBJ origin at the **bottom-left** of the texture image
  (``v`` grows upward). Texture arrays are stored top row first, so texel ``(row, col)`` has
  ``v = 1 - (row + 0.5) / H``, ``u = (col + 0.5) / W``. The render path converts to Mitsuba's
  top-left convention (``v' = 1 - v``) in one place (:mod:`mitsuface.render`).
* Meshes are stored OBJ-style: positions are *welded* (one row per surface point, so geometry
  is watertight under deformation) and UVs are indexed per face corner (``face_uv``), so UV
  seams do not split the geometry. :meth:`Mesh.split_for_render` splits at seams.
* Colours: linear RGB float32 in memory; sRGB only in 8-bit files.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class Mesh:
    """Triangle mesh with per-corner UVs.

    vertices: (V, 3) float32, world space, metres.
    faces:    (F, 3) int32, indices into ``vertices``, counter-clockwise seen from outside.
    uv:       (T, 2) float32 in [0, 1], OBJ convention (origin bottom-left).
    face_uv:  (F, 3) int32, indices into ``uv`` for each face corner.
    """

    vertices: np.ndarray
    faces: np.ndarray
    uv: np.ndarray
    face_uv: np.ndarray

    def __post_init__(self):
        v, f, t, ft = self.vertices, self.faces, self.uv, self.face_uv
        if v.ndim != 2 or v.shape[1] != 3:
            raise ValueError(f"Mesh: expected (V, 3) vertices, got {v.shape}")
        if f.ndim != 2 or f.shape[1] != 3:
            raise ValueError(f"Mesh: expected (F, 3) faces, got {f.shape}")
        if t.ndim != 2 or t.shape[1] != 2:
            raise ValueError(f"Mesh: expected (T, 2) uv, got {t.shape}")
        if ft.shape != f.shape:
            raise ValueError(f"Mesh: face_uv {ft.shape} must match faces {f.shape}")

    @property
    def n_vertices(self) -> int:
        return int(self.vertices.shape[0])

    @property
    def n_faces(self) -> int:
        return int(self.faces.shape[0])

    def with_vertices(self, vertices: np.ndarray) -> "Mesh":
        """Same topology and UVs, new (V, 3) positions."""
        return Mesh(np.asarray(vertices, np.float32), self.faces, self.uv, self.face_uv)

    def split_for_render(self):
        """Split vertices at UV seams for renderers that need one UV per vertex.

        Returns ``(index, faces, uv)``: ``index`` (R,) int32 maps each render vertex to its
        welded vertex (``render_positions = vertices[index]``), ``faces`` (F, 3) int32 into the
        render vertices, ``uv`` (R, 2) float32 in the OBJ convention.
        """
        pairs = np.stack([self.faces.reshape(-1), self.face_uv.reshape(-1)], axis=1)
        uniq, inverse = np.unique(pairs, axis=0, return_inverse=True)
        faces = inverse.reshape(-1, 3).astype(np.int32)
        return uniq[:, 0].astype(np.int32), faces, self.uv[uniq[:, 1]].astype(np.float32)


@dataclass(frozen=True)
class Skeleton:
    """Joint hierarchy at rest.

    names:        (J,) joint names.
    parents:      (J,) int32, parent index, -1 for the root; parents precede children.
    positions:    (J, 3) float32, rest joint positions, world space, metres.
    orientations: (J, 3, 3) float32, rest joint frames (columns = local x, y, z axes in world).
    """

    names: tuple
    parents: np.ndarray
    positions: np.ndarray
    orientations: np.ndarray

    def index(self, name: str) -> int:
        return self.names.index(name)


@dataclass(frozen=True)
class Template:
    """A rigged template head (our MetaHuman stand-in).

    mesh:              neutral head :class:`Mesh` (welded vertices V).
    region:            (F,) int16, semantic label per face, index into ``region_names``.
    region_names:      tuple of region names (skin, scalp, nose, upper_lip, lower_lip,
                       mouth_interior, brow_left, brow_right, eye_left, eye_right, ears, neck, ...).
                       "left" is the subject's left (+X side).
    identity_names:    (K,) names of the identity targets.
    identity_basis:    (K, V, 3) float32, metres, vertex deltas of the identity basis N.
    expression_names:  (E,) names (ARKit face units for the MakeHuman template).
    expression_basis:  (E, V, 3) float32, metres, vertex deltas of the expression blendshapes.
    skeleton:          :class:`Skeleton` of head, neck, jaw, eye and face joints.
    skin_weights:      (V, J) float32, linear blend skinning weights, rows sum to 1.
    albedo:            (H, W, 3) float32 linear RGB default albedo texture (top row first).
    """

    name: str
    mesh: Mesh
    region: np.ndarray
    region_names: tuple
    identity_names: tuple
    identity_basis: np.ndarray
    expression_names: tuple
    expression_basis: np.ndarray
    skeleton: Skeleton
    skin_weights: np.ndarray
    albedo: np.ndarray
    info: dict = field(default_factory=dict)

    def shape(self, identity=None, expression=None) -> np.ndarray:
        """Vertices of ``mesh + N·identity + B·expression``.

        identity:   (K,) weights or a {name: weight} dict (missing names are 0).
        expression: (E,) weights or a {name: weight} dict.
        Returns (V, 3) float32 metres.
        """
        v = self.mesh.vertices.astype(np.float64).copy()
        for w, names, basis in ((identity, self.identity_names, self.identity_basis),
                                (expression, self.expression_names, self.expression_basis)):
            if w is None:
                continue
            if isinstance(w, dict):
                unknown = [k for k in w if k not in names]
                if unknown:
                    raise KeyError(f"unknown target(s) {unknown}; known: {', '.join(names)}")
                vec = np.zeros(len(names))
                for k, x in w.items():
                    vec[names.index(k)] = x
            else:
                vec = np.asarray(w, np.float64)
                if vec.shape != (len(names),):
                    raise ValueError(f"expected ({len(names)},) weights, got {vec.shape}")
            nz = np.nonzero(vec)[0]
            if len(nz):
                v += np.tensordot(vec[nz], basis[nz].astype(np.float64), axes=1)
        return v.astype(np.float32)

    def region_id(self, name: str) -> int:
        return self.region_names.index(name)


@dataclass(frozen=True)
class LightingSH:
    """Order-2 real spherical-harmonics radiance: ``coeffs`` (9, 3) float32 linear RGB.

    The environment radiance in world direction ω is L(ω) = Σ_k coeffs[k] · Y_k(ω), with
    Y_k the real SH basis in Dr.Jit's ``dr.sh_eval`` ordering (l = 0, 1, 2; m = -l..l).
    """

    coeffs: np.ndarray


@dataclass(frozen=True)
class Landmarks:
    """2-D face landmarks of one image from a tracker (MediaPipe FaceLandmarker: 478 points).

    xy:     (L, 2) float64 pixels (u, v), OpenCV convention of :mod:`mitsuface.camera`
            (the centre of the top-left pixel is (0, 0)).
    z:      (L,) float64 the tracker's relative depth, in pixels (MediaPipe's normalised z × W;
            smaller = closer to the camera, origin near the head centre). Not metric.
    width, height: size of the image the landmarks refer to (after EXIF orientation), pixels.
    tracker: name of the landmark set, e.g. "mediapipe_face_landmarker_478"; index i of ``xy``
            is the tracker's landmark number i.
    """

    xy: np.ndarray
    z: np.ndarray
    width: int
    height: int
    tracker: str = "mediapipe_face_landmarker_478"

    def __post_init__(self):
        if self.xy.ndim != 2 or self.xy.shape[1] != 2:
            raise ValueError(f"Landmarks: expected (L, 2) xy, got {self.xy.shape}")
        if self.z.shape != (self.xy.shape[0],):
            raise ValueError(f"Landmarks: expected ({self.xy.shape[0]},) z, got {self.z.shape}")

    def to_dict(self) -> dict:
        return {"tracker": self.tracker, "width": self.width, "height": self.height,
                "convention": "OpenCV pixels (top-left pixel centre at 0,0); z in pixels",
                "xy": np.round(self.xy, 3).tolist(), "z": np.round(self.z, 3).tolist()}


#: Semantic face regions every template labels (index = label id in ``Template.region``).
#: "left"/"right" are the subject's own left/right (left = +X).
REGION_NAMES = (
    "skin", "scalp", "nose", "upper_lip", "lower_lip", "mouth_interior",
    "brow_left", "brow_right", "eye_left", "eye_right", "ears", "neck",
)

#: Joint names every template skeleton provides (more may follow).
REQUIRED_JOINTS = ("neck", "head", "jaw", "eye_left", "eye_right")
