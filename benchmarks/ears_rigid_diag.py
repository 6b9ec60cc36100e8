"""Diagnosis: would the refined ears be better left rigid (moved only with the face)?

    .venv/bin/python benchmarks/ears_rigid_diag.py RUN TRUTH [STAGE]

RUN: a finished ``mitsuface refine`` run (``start/vertices.npy``, ``STAGE/vertices.npy``, STAGE
default ``refine_1``); TRUTH: the subject's ``truth`` folder. The face's rigid motion (Umeyama,
no scale, over the skin / nose / lip / brow / eye vertices) from the start mesh to STAGE's; the
ear vertices' mean displacement as refined and as that rigid motion would move them; and the
face-crop evaluation (``mitsuface evaluate``: median and regions) of the mesh as refined, with
the ears replaced by the rigidly moved start ears, and with every non-face vertex so replaced.
Prints only; README "Stiffer ears" quotes it for seeds 57, 59, 61, 62, 65.
"""
import sys
import tempfile
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "benchmarks"))

FACE = ("skin", "nose", "upper_lip", "lower_lip", "brow_left", "brow_right", "eye_left", "eye_right")


def main():
    import trimesh
    from mitsuface.evaluate import align_rigid_landmarks, vertex_labels
    from mitsuface.template import load_template
    from refine import geometry
    if len(sys.argv) < 3:
        raise SystemExit(__doc__)
    run, truth = Path(sys.argv[1]), Path(sys.argv[2])
    stage = sys.argv[3] if len(sys.argv) > 3 else "refine_1"
    t = load_template("makehuman")
    v0 = np.load(run / "start" / "vertices.npy").astype(np.float64)
    vk = np.load(run / stage / "vertices.npy").astype(np.float64)
    lab = vertex_labels(t.mesh.faces, t.region, len(v0))
    ear = lab == t.region_id("ears")
    face = np.isin(lab, [t.region_id(n) for n in FACE])
    R, tt = align_rigid_landmarks(v0[face], vk[face])
    ang = np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1)))
    rig = v0 @ R.T + tt
    print(f"face rigid motion {ang:.3f}°, {1e3 * np.linalg.norm(tt):.2f} mm; ear displacement "
          f"{1e3 * np.linalg.norm(vk[ear] - v0[ear], axis=1).mean():.2f} mm mean as refined, "
          f"{1e3 * np.linalg.norm(rig[ear] - v0[ear], axis=1).mean():.2f} mm rigid")
    with tempfile.TemporaryDirectory() as td:
        for name, mask in (("as refined", None), ("ears rigid", ear), ("all non-face rigid", ~face)):
            v = vk.copy()
            if mask is not None:
                v[mask] = rig[mask]
            p = Path(td) / "m.ply"
            trimesh.Trimesh(v.astype(np.float32), t.mesh.faces, process=False).export(p)
            g = geometry(p, truth)
            print(f"{name:20s} median {g['median_mm']:.4f} mm  ears {g['regions_median_mm']['ears']:.4f} mm  "
                  f"{g['regions_median_mm']}")


if __name__ == "__main__":
    main()
