"""Diagnosis: is the cross-view shading ratio a usable normal cue for the refinement?

    .venv/bin/python benchmarks/shading_ratio_diag.py "[21,22,23]"

A surface point X seen in photos j and k has the same albedo in both, so with the light fixed
in the world while the head turns, log(I_j(X) / I_k(X)) = log(E_j(n) / E_k(n)) for a diffuse
surface (E: irradiance of each view's head-frame SH lighting, ``align/lighting.json``; normals
n). Over the truth mesh's face-crop points visible in both (truth cameras), this compares the
residual of that model with the truth normals and with the landmark-fitted start's normals (same
topology), after removing a constant offset. Needs the runs of benchmarks/metric_scale.py
(--label seeds21-25) and benchmarks/truth_cameras.py (runs/bench/truthcam/seeds21-25).
Prints per pair: the spread of the observed log ratio, the residual MAD with truth / start
normals, and the spread of the model difference between the two normal fields (the signal).
"""
import json, sys
from pathlib import Path
import numpy as np
from mitsuface.camera import Camera
from mitsuface.evaluate import load_mesh_file
from mitsuface.imageio import srgb_decode
from mitsuface.project_photons import fitted_head
from mitsuface.refine_run import view_lighting
from mitsuface.render import raycast, raycast_pixels
from mitsuface.scene import vertex_normals
from mitsuface.sh import sh_irradiance
from mitsuface.template import load_template
import cv2
t = load_template("makehuman")
for seed in eval(sys.argv[1]):
    run = Path(f"runs/bench/truthcam/seeds21-25/seed{seed:04d}")     # truth cameras, fitted frame
    cap = Path(f"runs/bench/refine_captures/seed{seed:04d}_512")
    truth = load_mesh_file(cap / "truth" / "mesh.ply")
    views = json.loads((cap / "truth" / "views.json").read_text())
    tc = {v: Camera.from_json(views[v]["camera"]) for v in ("front", "left45", "right45")}
    start = fitted_head(Path(f"runs/bench/metric_scale/seeds21-25/seed{seed:04d}"), t)
    light = view_lighting(run, tc)      # head yaw from the truth cameras; SH estimated by align
    img = {v: srgb_decode(cv2.cvtColor(cv2.imread(str(cap / "capture" / f"{v}.jpg")), cv2.COLOR_BGR2RGB).astype(np.float32) / 255) for v in tc}
    vn_t = vertex_normals(np.asarray(truth.vertices, np.float64), np.asarray(truth.faces))
    vn_s = vertex_normals(np.asarray(start.vertices, np.float64), np.asarray(start.faces))
    F = np.asarray(truth.faces)
    for j, k in (("front", "left45"), ("front", "right45")):
        rc = raycast(truth, tc[k])
        m = rc["mask"]
        ys, xs = np.nonzero(m)
        sel = (ys % 2 == 0) & (xs % 2 == 0)
        ys, xs = ys[sel], xs[sel]
        fid, bary, X = rc["face_id"][ys, xs], rc["bary"][ys, xs], rc["position"][ys, xs].astype(np.float64)
        uj = tc[j].project(X)
        hj = raycast_pixels(truth, tc[j], uj)
        vis = hj["mask"] & (np.linalg.norm(np.nan_to_num(hj["position"]) - X, axis=1) < 1e-3)
        # face crop: within 9 cm of the nose tip
        tip = np.asarray(truth.vertices)[np.argmax(np.asarray(truth.vertices)[:, 2])]
        vis &= np.linalg.norm(X - tip, axis=1) < 0.09
        ys, xs, fid, bary, uj = ys[vis], xs[vis], fid[vis], bary[vis], uj[vis]
        Ik = img[k][ys, xs].mean(-1)
        gj = np.ascontiguousarray(img[j].mean(-1)).astype(np.float32)
        Ij = cv2.remap(gj, uj[:, 0].astype(np.float32).reshape(-1, 1), uj[:, 1].astype(np.float32).reshape(-1, 1), cv2.INTER_LINEAR).ravel()
        def logratio(vn):
            n = (vn[F[fid]] * bary[:, :, None]).sum(1); n /= np.linalg.norm(n, axis=1, keepdims=True)
            return (np.log(sh_irradiance(light[j], n).mean(1))
                    - np.log(sh_irradiance(light[k], n).mean(1)))
        obs = np.log(np.maximum(Ij, 1e-4)) - np.log(np.maximum(Ik, 1e-4))
        rt, rs = obs - logratio(vn_t), obs - logratio(vn_s)
        # remove a constant (white balance / exposure) offset
        rt -= np.median(rt); rs -= np.median(rs)
        print(seed, f"{j}->{k}", "n", len(obs), "obs std %.4f | residual MAD truth normals %.4f, start normals %.4f" % (
            np.std(obs), np.median(np.abs(rt)), np.median(np.abs(rs))),
              "| model-diff std %.4f" % np.std(logratio(vn_t) - logratio(vn_s)))
