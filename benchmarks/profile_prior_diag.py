"""Profile cameras placed from the pose prior: which front camera, and which photo regions.

    .venv/bin/python benchmarks/profile_prior_diag.py --seeds 121-124 \\
        --runs 'runs/bench/s32/al/A{seed}' --out benchmarks/results/profile_prior_s33.json

Offline, on finished ``mitsuface align`` runs whose profiles had no landmarks (nothing in the runs
is changed). For each profile view, from two front cameras — the align stage's
(``poses_landmarks/front.json``: the landmark + dense fit the prior is turned from) and the
three-view bundle's (``poses_three_view/front.json``, else ``poses/front.json``) — the pose prior
(that front turned by the nominal ±90°, :func:`mitsuface.align_rigid.yawed_camera`) is aligned
to the photo's regions (:func:`mitsuface.pipeline.profile_pose`, head fixed) with
``("face", "lips", "eye_left", "eye_right")`` (the regions until session 33) and with the face
silhouette alone (:data:`mitsuface.pipeline.PROFILE_REGIONS`). Error: the rotation of the
profile camera relative to the bundled front camera against the truth's relative rotation
(degrees; free of the head-frame gauge), for the prior and both alignments; ``gate``: the
angle :func:`mitsuface.pipeline.gated_profiles` measures against the bundled front turned by
±90° (≤ :data:`mitsuface.pipeline.PROFILE_GATE_DEG` joins). ``run``: the run's own profile
pose (``poses_landmarks/<view>.json``, as the align stage left it).
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

ALL_REGIONS = ("face", "lips", "eye_left", "eye_right")


def diagnose(run: Path, capture: Path, t, seg) -> dict:
    import mitsuface.pipeline as P
    from mitsuface.align_rigid import rotation_angle_deg, yawed_camera
    from mitsuface.camera import Camera
    from mitsuface.detect_landmarks import load_rgb8
    from mitsuface.project_photons import _photo_path

    cam = lambda p: Camera.from_json(p.read_text())  # noqa: E731
    ident = json.loads((run / "identity.json").read_text())
    s = float(ident.get("scale") or 1.0)
    truth = {v: Camera.from_json(d["camera"])
             for v, d in json.loads((capture / "truth" / "views.json").read_text()).items()}
    three = run / "poses_three_view" / "front.json"
    fronts = {"align_stage_front": cam(run / "poses_landmarks" / "front.json"),
              "bundled_front": cam(three if three.is_file() else run / "poses" / "front.json")}
    bf = fronts["bundled_front"]

    def rel(c, v):
        return round(float(rotation_angle_deg(c.R @ bf.R.T, truth[v].R @ truth["front"].R.T)), 3)

    def gate(c, v):
        return round(float(rotation_angle_deg(c.R, yawed_camera(bf, P._PROFILE_YAW[v]).R)), 3)

    out = {"run": str(run), "front_vs_truth_deg": {
        k: round(float(rotation_angle_deg(c.R, truth["front"].R)), 3) for k, c in fronts.items()}}
    for v in P._PROFILE_YAW:
        info = run / "poses" / f"{v}.info.json"
        if not info.is_file() or json.loads(info.read_text()).get("source") != "prior":
            continue
        photo = load_rgb8(_photo_path(capture, run, v))
        own = cam(run / "poses_landmarks" / f"{v}.json")
        res = {"run": {"error_deg": rel(own, v), "gate_deg": gate(own, v)}}
        for name, fc in fronts.items():
            prior = yawed_camera(fc, P._PROFILE_YAW[v])
            row = {"prior": {"error_deg": rel(prior, v), "gate_deg": gate(prior, v)}}
            for rname, regs in (("all_regions", ALL_REGIONS), ("face_only", ("face",))):
                c, _ = P.profile_pose(seg, t, ident["identity"], photo, v, fc, s, segment=False,
                                      regions=regs)
                row[rname] = {"error_deg": rel(c, v), "gate_deg": gate(c, v)}
            res[name] = row
        out[v] = res
    return out


def main(argv=None) -> int:
    from benchmarks.common import seeds_cli
    from mitsuface.pipeline import _segment_module
    from mitsuface.template import load_template
    t, seg = load_template("makehuman"), _segment_module()
    return seeds_cli(__doc__, "profile_prior_diag",
                     lambda seed, run, capture: diagnose(run, capture, t, seg), argv=argv)


if __name__ == "__main__":
    raise SystemExit(main())
