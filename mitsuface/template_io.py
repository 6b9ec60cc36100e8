"""Save and load a :class:`~mitsuface.types.Template` as one uncompressed ``.npz`` file.

Layout (all arrays as in :mod:`mitsuface.types`; strings as unicode arrays)::

    format                  () str   "mitsuface-template/1"
    name                    () str
    mesh_vertices (V, 3) float32 m   mesh_faces (F, 3) int32
    mesh_uv       (T, 2) float32     mesh_face_uv (F, 3) int32
    region        (F,) int16         region_names (R,) str
    identity_names (K,) str          identity_basis (K, V, 3) float32 m
    expression_names (E,) str        expression_basis (E, V, 3) float32 m
    skeleton_names (J,) str          skeleton_parents (J,) int32
    skeleton_positions (J, 3) float32 m   skeleton_orientations (J, 3, 3) float32
    skin_weights  (V, J) float32     albedo (H, W, 3) float32 linear RGB
    info          () str             JSON of ``Template.info``

Writes are atomic (temporary file in the same folder, then ``os.replace``).
"""
from __future__ import annotations

import json
import os
import tempfile
import zipfile
from pathlib import Path

import numpy as np

from mitsuface.errors import InputError
from mitsuface.types import Mesh, Skeleton, Template

FORMAT = "mitsuface-template/1"
_KEYS = ("format", "name", "mesh_vertices", "mesh_faces", "mesh_uv", "mesh_face_uv", "region",
         "region_names", "identity_names", "identity_basis", "expression_names",
         "expression_basis", "skeleton_names", "skeleton_parents", "skeleton_positions",
         "skeleton_orientations", "skin_weights", "albedo", "info")


def _names(seq) -> np.ndarray:
    return np.array([str(s) for s in seq], dtype=np.str_).reshape(-1)


def save_template_npz(t: Template, path) -> Path:
    """Write ``t`` to ``path`` (a ``.npz``) atomically; returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    sk = t.skeleton
    arrays = {
        "format": np.array(FORMAT), "name": np.array(str(t.name)),
        "mesh_vertices": t.mesh.vertices, "mesh_faces": t.mesh.faces,
        "mesh_uv": t.mesh.uv, "mesh_face_uv": t.mesh.face_uv,
        "region": t.region, "region_names": _names(t.region_names),
        "identity_names": _names(t.identity_names), "identity_basis": t.identity_basis,
        "expression_names": _names(t.expression_names), "expression_basis": t.expression_basis,
        "skeleton_names": _names(sk.names), "skeleton_parents": sk.parents,
        "skeleton_positions": sk.positions, "skeleton_orientations": sk.orientations,
        "skin_weights": t.skin_weights, "albedo": t.albedo,
        "info": np.array(json.dumps(t.info, sort_keys=True)),
    }
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            np.savez(fh, **arrays)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def load_template_npz(path) -> Template:
    """Read a Template written by :func:`save_template_npz`.

    Raises :class:`~mitsuface.errors.InputError` naming the file when it is missing, not a
    template archive, truncated, or has inconsistent shapes.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"load_template_npz(): '{path}' does not exist")
    try:
        with np.load(path, allow_pickle=False) as z:
            missing = [k for k in _KEYS if k not in z.files]
            if missing:
                raise InputError(f"load_template_npz(): '{path}' is not a template archive "
                                 f"(missing {', '.join(missing)})")
            a = {k: z[k] for k in _KEYS}
    except InputError:
        raise
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, KeyError) as e:
        raise InputError(f"load_template_npz(): '{path}' is unreadable or truncated: {e}") from None
    if str(a["format"]) != FORMAT:
        raise InputError(f"load_template_npz(): '{path}' has format {str(a['format'])!r}, "
                         f"expected {FORMAT!r}")
    try:
        mesh = Mesh(a["mesh_vertices"], a["mesh_faces"], a["mesh_uv"], a["mesh_face_uv"])
        sk = Skeleton(tuple(str(s) for s in a["skeleton_names"]), a["skeleton_parents"],
                      a["skeleton_positions"], a["skeleton_orientations"])
        V, J = mesh.n_vertices, len(sk.names)
        checks = [("region", a["region"].shape, (mesh.n_faces,)),
                  ("identity_basis", a["identity_basis"].shape,
                   (len(a["identity_names"]), V, 3)),
                  ("expression_basis", a["expression_basis"].shape,
                   (len(a["expression_names"]), V, 3)),
                  ("skin_weights", a["skin_weights"].shape, (V, J))]
        for key, got, want in checks:
            if tuple(got) != tuple(want):
                raise ValueError(f"{key} has shape {tuple(got)}, expected {tuple(want)}")
        info = json.loads(str(a["info"]))
    except (ValueError, TypeError) as e:
        raise InputError(f"load_template_npz(): '{path}' is inconsistent: {e}") from None
    return Template(
        name=str(a["name"]), mesh=mesh, region=a["region"],
        region_names=tuple(str(s) for s in a["region_names"]),
        identity_names=tuple(str(s) for s in a["identity_names"]),
        identity_basis=a["identity_basis"],
        expression_names=tuple(str(s) for s in a["expression_names"]),
        expression_basis=a["expression_basis"], skeleton=sk, skin_weights=a["skin_weights"],
        albedo=a["albedo"], info=info)
