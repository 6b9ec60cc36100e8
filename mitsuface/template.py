"""Public entry to the template heads: ``load_template("makehuman")`` or an ICT-FaceKit folder.

The MakeHuman template is built by :func:`mitsuface.load_makehuman.build_makehuman` (about 2 s)
and cached as an ``.npz`` under ``assets_dir()/templates``, keyed by :data:`VERSION` and the
sha256 of the pinned anny wheel it came from (and a hash of the builder's source); loading from the cache takes well under 2 s.
Conventions (metres, +Y up, face along +Z, head joint at the origin): :mod:`mitsuface.types`.
"""
from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from mitsuface.errors import InputError
from mitsuface.types import Mesh, Skeleton, Template

#: Bump when the builder's output changes; old cache files are then ignored.
VERSION = "mh2"

_ARRAYS = ("vertices", "faces", "uv", "face_uv", "region", "identity_basis", "expression_basis",
           "parents", "positions", "orientations", "skin_weights", "albedo")


def load_template(name_or_path: str | os.PathLike = "makehuman") -> Template:
    """Return a :class:`Template`.

    ``"makehuman"``: the MakeHuman CC0 head (cached build). An existing directory: an
    ICT-FaceKit model, via :func:`mitsuface.load_ict.load_ict`. Anything else: InputError.
    """
    if isinstance(name_or_path, str) and name_or_path == "makehuman":
        return _makehuman()
    if isinstance(name_or_path, (str, os.PathLike)) and Path(name_or_path).is_dir():
        from mitsuface.load_ict import load_ict
        return load_ict(name_or_path)
    text = str(name_or_path)
    if os.sep in text or text.startswith("."):
        raise InputError(f"template folder '{text}' does not exist")
    raise InputError(f"unknown template {text!r}: expected 'makehuman' or a folder "
                     "with an ICT-FaceKit model")


def cache_path() -> Path:
    """Cache file: keyed by VERSION, the anny wheel's sha256 and the builder's source hash."""
    import hashlib

    from mitsuface import load_makehuman
    from mitsuface.assets import ANNY, assets_dir
    src = hashlib.sha256(Path(load_makehuman.__file__).read_bytes()).hexdigest()[:8]
    return assets_dir() / "templates" / f"makehuman-{VERSION}-{ANNY['sha256'][:12]}-{src}.npz"


def _makehuman() -> Template:
    path = cache_path()
    if path.exists():
        try:
            return read_npz(path)
        except (OSError, ValueError, KeyError):
            pass                                        # corrupt cache: rebuild and overwrite
    from mitsuface.load_makehuman import build_makehuman
    t = build_makehuman()
    write_npz(t, path)
    return t


def write_npz(t: Template, path: Path) -> None:
    """Save ``t`` atomically (tmp file + os.replace)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    m, s = t.mesh, t.skeleton
    arrays = dict(vertices=m.vertices, faces=m.faces, uv=m.uv, face_uv=m.face_uv,
                  region=t.region, identity_basis=t.identity_basis,
                  expression_basis=t.expression_basis, parents=s.parents,
                  positions=s.positions, orientations=s.orientations,
                  skin_weights=t.skin_weights, albedo=t.albedo)
    meta = dict(name=t.name, region_names=list(t.region_names),
                identity_names=list(t.identity_names),
                expression_names=list(t.expression_names), joint_names=list(s.names),
                info=t.info)
    tmp = path.with_name(path.name + f".{os.getpid()}.tmp")
    with open(tmp, "wb") as fh:
        np.savez(fh, meta=np.array(json.dumps(meta)), **arrays)
    os.replace(tmp, path)


def read_npz(path: Path) -> Template:
    with np.load(path, allow_pickle=False) as z:
        a = {k: z[k] for k in _ARRAYS}
        meta = json.loads(str(z["meta"]))
    return Template(
        name=meta["name"], mesh=Mesh(a["vertices"], a["faces"], a["uv"], a["face_uv"]),
        region=a["region"], region_names=tuple(meta["region_names"]),
        identity_names=tuple(meta["identity_names"]), identity_basis=a["identity_basis"],
        expression_names=tuple(meta["expression_names"]),
        expression_basis=a["expression_basis"],
        skeleton=Skeleton(tuple(meta["joint_names"]), a["parents"], a["positions"],
                          a["orientations"]),
        skin_weights=a["skin_weights"], albedo=a["albedo"], info=meta["info"])


def template_info(t: Template) -> dict:
    """Summary for humans and the CLI (counts and names)."""
    return {
        "name": t.name, "n_vertices": t.mesh.n_vertices, "n_faces": t.mesh.n_faces,
        "regions": {n: int((t.region == i).sum()) for i, n in enumerate(t.region_names)},
        "n_identity": len(t.identity_names), "identity_names": list(t.identity_names),
        "n_expressions": len(t.expression_names), "expression_names": list(t.expression_names),
        "joints": list(t.skeleton.names),
    }
