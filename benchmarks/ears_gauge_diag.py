"""Do the ears rise because the face turns? A diagnostic on finished `mitsuface refine` runs.

The evaluation aligns each mesh to the truth by ICP on the face crop (``evaluate.geometry_errors``),
so the ears, 7–10 cm from the crop's centre, are measured in the face's frame. If the refinement
turns the face as a whole (e.g. into the common orientation error the cameras share, relative to
the head) while the ears stay, the ears' error grows by about that turn × their distance without
the ears having moved the wrong way. Per run (outer iteration 0: ``start`` → ``refine_0``) this
reports, for each ear (truth x > / ≤ the nose tip's):

* ``moved_mm``: median |Δv| of its vertices between the two meshes, in the mesh frame, and
  ``moved_normal_mm`` its median component along the start mesh's vertex normals;
* ``error_start_mm`` / ``error_refined_mm``: the evaluation's median ear error of the two meshes;
* the turn of the evaluation's ICP map between them (``gauge_change_rotvec_deg``, rotation
  vector in the truth frame: x pitch, y yaw, z roll) and its shift;
* ``ears_refined_in_start_gauge_mm``: the refined ears' median error with the start mesh's map.

And, from the run's ``align/poses`` against the truth views (``evaluate.head_gauge``), the bundled
cameras' rotation error relative to the fitted head as a rotation vector per view, the common
error the face may turn into.

    .venv/bin/python benchmarks/ears_gauge_diag.py runs/bench/refine/s19_full_89/full/seed0089 ... \\
        --out benchmarks/results/ears_gauge_diag_s20.json
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import runs_cli  # noqa: E402  (benchmarks/common.py)


def diagnose(run: Path) -> dict:
    import trimesh
    from scipy.spatial.transform import Rotation
    from mitsuface.camera import Camera
    from mitsuface.evaluate import (REGION_NAMES, SurfaceIndex, _load_landmarks, _same_topology_landmarks,
                                    evaluation_regions, gauge_camera, geometry_errors, head_gauge,
                                    load_mesh_file)
    st = json.loads((run / "stages.json").read_text())
    truth_dir = Path(st["capture"]) / "truth"
    truth = load_mesh_file(truth_dir / "mesh.ply")
    nose = truth.vertices[np.argmax(truth.vertices[:, 2])]
    regs = evaluation_regions(np.load(truth_dir / "vertex_regions.npy"), REGION_NAMES, truth.vertices, nose)

    def ge_of(m):
        return geometry_errors(m, truth, _load_landmarks(truth_dir / "landmarks_3d.json"),
                               _same_topology_landmarks(m, truth, truth_dir / "landmarks.json"), regs)

    s, r0 = load_mesh_file(run / "start" / "mesh.ply"), load_mesh_file(run / "refine_0" / "mesh.ply")
    n = trimesh.Trimesh(s.vertices, s.faces, process=False).vertex_normals
    gs, g0 = ge_of(s), ge_of(r0)
    d = r0.vertices - s.vertices
    ears = {}
    for side, sm in (("left", truth.vertices[:, 0] - nose[0] > 0), ("right", truth.vertices[:, 0] - nose[0] <= 0)):
        m = regs["ears"] & sm
        ears[side] = {"moved_mm": round(float(np.median(np.linalg.norm(d[m], axis=1))) * 1e3, 3),
                      "moved_normal_mm": round(float(np.median(np.sum(d[m] * n[m], 1))) * 1e3, 3),
                      "error_start_mm": round(float(np.nanmedian(gs.errors_m[m])) * 1e3, 3),
                      "error_refined_mm": round(float(np.nanmedian(g0.errors_m[m])) * 1e3, 3)}
    al = r0.vertices @ gs.R.T + gs.t
    e = SurfaceIndex(al, r0.faces).closest(truth.vertices[regs["ears"]])[1]
    out = {"run": str(run), "ears": ears,
           "gauge_change_rotvec_deg": [round(float(x), 3) for x in
                                       Rotation.from_matrix(g0.R @ gs.R.T).as_rotvec(degrees=True)],
           "gauge_change_shift_mm": [round(float(x), 3) for x in (g0.t - gs.t) * 1e3],
           "ears_start_mm": round(float(np.nanmedian(gs.errors_m[regs["ears"]])) * 1e3, 3),
           "ears_refined_mm": round(float(np.nanmedian(g0.errors_m[regs["ears"]])) * 1e3, 3),
           "ears_refined_in_start_gauge_mm": round(float(np.median(e)) * 1e3, 3)}
    g = head_gauge(run / "align", truth_dir)
    views = json.loads((truth_dir / "views.json").read_text())
    if g is not None:
        cam = {}
        for v in st["config"]["views"]:
            pf = run / "align" / "poses" / f"{v}.json"
            if pf.is_file() and v in views:
                est = gauge_camera(Camera.from_json(pf.read_text()), g["R"], g["t"])
                tc = Camera.from_json(views[v]["camera"])
                cam[v] = [round(float(x), 3) for x in Rotation.from_matrix(tc.R.T @ est.R).as_rotvec(degrees=True)]
        out["camera_rotvec_deg_head_aligned"] = cam
    return out


def main():
    res = runs_cli(__doc__, "ears_gauge_diag", diagnose)
    for r in res["runs"]:
        print(r["run"], "face turn", r["gauge_change_rotvec_deg"], "cameras", r.get("camera_rotvec_deg_head_aligned"),
              "ears", r["ears_start_mm"], "->", r["ears_refined_mm"], "(start gauge", r["ears_refined_in_start_gauge_mm"], ")")


if __name__ == "__main__":
    main()
