"""§4.2 segmentation flow (mitsuface.warp_flow): EPE on known warps and photo→render IoU.

(a) Known warps: procedural face labels (warp_flow.synthetic_labels) warped by random smooth
    fields (harmonic and Gaussian-bump kinds, max |g| = --max-px at --size); end-point error of
    compute_flow inside the face (median, p90), with and without the Laplace post-process, and
    split into label-boundary band (where labels constrain f) vs region interiors.
(b) Real pipeline inputs: segment_face of a synthetic subject's capture/<view>.jpg (the photo) vs
    the segmentation of the *neutral template* seen from the truth camera (the aligned template
    render), in the variants of VARIANTS: render segmentation = ray-cast template labels
    (truth_to_seg) or segment_face of the template's RGB render (project_photons.segment_render,
    the same function as for the photo); photo prior = PnP template projection or the ray-cast
    labels (default: only the pipeline's variant, PIPELINE). Per-class IoU of
    warp_labels(seg_photo, f) vs seg_render before/after, the mean over
    project_photons.scored_classes and over all classes, and the time per flow.
    Captures are shared with benchmarks/segmentation.py (--work).
Both parts run the FlowParams sets of param_sets() named by --sets (default "previous", before
the λ_Δ schedule, and "default"; "refit*" = the opt-in smooth normal-constrained refit of
warp_flow.smooth_normal_fit). Part (a) merges into the sets already in --out; part (b) writes
--photo-key ("photo_refit_check": seeds 1-2, default vs the refit sets). segment_face is
developed concurrently: the "before" IoU depends on its version.

    .venv/bin/python benchmarks/warp_flow.py --seeds 1-5 --fields 3
    .venv/bin/python benchmarks/warp_flow.py --skip photo --fields 3 \
        --sets refit,refit_tangential,refit_tangential_1x150
    .venv/bin/python benchmarks/warp_flow.py --skip known --seeds 1-2 --photo-key photo_refit_check \
        --sets default,refit,refit_tangential,refit_tangential_1x150
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import machine, peak_rss_mib, write_json  # noqa: E402


VIEWS = ("front", "left45", "right45")


def stats(x) -> dict:
    x = np.asarray(x, np.float64)
    return {"mean": float(x.mean()), "median": float(np.median(x)), "p90": float(np.percentile(x, 90)),
            "min": float(x.min()), "max": float(x.max()), "n": int(x.size)}


#: Half-width (px) of the label-boundary band in which EPE counts as "boundary" in (a).
BAND_PX = 2


def boundary_band(labels: np.ndarray, r: int) -> np.ndarray:
    """(H, W) bool: pixels within r px (Chebyshev) of a 4-neighbour label change."""
    import cv2
    from mitsuface.warp_flow import dirichlet_mask
    m = dirichlet_mask(labels).astype(np.uint8)
    return cv2.dilate(m, np.ones((2 * r + 1, 2 * r + 1), np.uint8)).astype(bool)


def known_warps(size: int, n: int, max_px: float, params) -> dict:
    from mitsuface import warp_flow as wf
    out = {}
    for kind in ("harmonic", "bumps"):
        med, p90, med_nl, p90_nl, times = [], [], [], [], []
        split = {k: {"boundary": [], "interior": []} for k in ("laplace", "no_laplace")}
        for seed in range(n):
            g = wf.smooth_flow(size, max_px, seed, kind)
            photo, render = wf.synthetic_labels(size), wf.synthetic_labels(size, g)
            t0 = time.perf_counter()
            f0 = wf.optimise_flow(photo, render, params)
            t1 = time.perf_counter()
            f = wf.laplace_postprocess(f0, photo, params.dirichlet_band)
            times.append([t1 - t0, time.perf_counter() - t1])
            face = render > 0
            bnd = face & boundary_band(render, BAND_PX)
            for ff, m, p in ((f, med, p90), (f0, med_nl, p90_nl)):
                e = np.linalg.norm(ff - g, axis=2)[face]
                m.append(float(np.median(e)))
                p.append(float(np.percentile(e, 90)))
            for ff, key in ((f, "laplace"), (f0, "no_laplace")):
                e = np.linalg.norm(ff - g, axis=2)
                split[key]["boundary"].append(float(np.median(e[bnd])))
                split[key]["interior"].append(float(np.median(e[face & ~bnd])))
            print(f"{kind} seed {seed}: EPE median {med[-1]:.3f} p90 {p90[-1]:.3f} "
                  f"(no_laplace {med_nl[-1]:.3f}); boundary/interior "
                  f"{split['laplace']['boundary'][-1]:.3f}/{split['laplace']['interior'][-1]:.3f} "
                  f"(no_laplace {split['no_laplace']['boundary'][-1]:.3f}/"
                  f"{split['no_laplace']['interior'][-1]:.3f}) "
                  f"{times[-1][0]:.1f}+{times[-1][1]:.2f} s", flush=True)
        out[kind] = {"epe_median_px": stats(med), "epe_p90_px": stats(p90),
                     "no_laplace_epe_median_px": stats(med_nl),
                     "no_laplace_epe_p90_px": stats(p90_nl),
                     **{f"{'' if k == 'laplace' else 'no_laplace_'}epe_median_{r}_px": stats(x)
                        for k, d in split.items() for r, x in d.items()},
                     "time_opt_s": stats([t[0] for t in times]),
                     "time_laplace_s": stats([t[1] for t in times])}
    out["note"] = (f"boundary = face pixels within {BAND_PX} px of a label change of the render "
                   "labels (where L_seg constrains f, normal component); interior = the rest of "
                   "the face. Inside a uniform region the labels carry no information about f: "
                   "the optimiser fills it by the Δ₅ₓ₅ prior and the Laplace post-process by the "
                   "harmonic interpolant of the boundary values, so a non-harmonic field "
                   "(Gaussian bumps) is unobservable there and its interior EPE measures the prior")
    return out


#: (photo segmentation prior, render segmentation) variants of (b). "template": segment_face's
#: own PnP template projection; "raycast": the aligned template's ray-cast labels (truth_to_seg,
#: what the pipeline passes as prior); render "segment_face": project_photons.segment_render.
VARIANTS = {"photo_template__render_raycast": ("template", "raycast"),
            "photo_template__render_segment_face": ("template", "segment_face"),
            "photo_raycast__render_raycast": ("raycast", "raycast"),
            "photo_raycast__render_segment_face": ("raycast", "segment_face")}
#: The pipeline's variant (align writes Seg(I^R) with the ray-cast prior; surrogate_view uses the
#: ray-cast render labels).
PIPELINE = "photo_raycast__render_raycast"


def param_sets() -> dict:
    """{name: FlowParams}: "previous" = the settings before the λ_Δ schedule / Dirichlet band
    (λ_Δ 0.1 at every level, blur 0.7 px at the finest level, the paper's Dirichlet set);
    "refit" / "refit_tangential" = the opt-in smooth normal-constrained refit
    (warp_flow.smooth_normal_fit, μ 1e-3, 8-px grid, 2 rounds × 50 Adam steps after a 50-step
    finest level; f replaced by the fit, or only its component along the label boundaries);
    "refit_tangential_1x150": one round, tangential component only, 150 Adam steps after it;
    "refit_pyramid": μ 1e-2, tangential component only, inside the pyramid at every level with
    short side ≥ 64 (half the level's steps, fit, max(50, other half) steps); its variants:
    "…16" from 16², "…_fine100" 100 steps after each fit, "…_nofine" not at the finest level,
    "…_tp_c2" thin-plate prior, μ 3e-2, 2 (fit, steps) rounds per level ("…_mu1e-2": μ 1e-2,
    "…_tp_c3": 3 rounds), "…_fade1/3": the finest-level change faded out within 1/3 px of the
    inner features (FlowParams.refit_feature_fade).
    The benchmark runs --sets (default: previous, default)."""
    from dataclasses import replace
    from mitsuface.warp_flow import FlowParams
    # the defaults before the refit became the default (2026-12-13); the refit sets start there
    d = replace(FlowParams(), refit_mu=0.0, refit_spacing=4, refit_iters=100, refit_cycles=1,
                refit_tangential_only=False, refit_prior="lap5", refit_min_size=0,
                refit_max_size=0, refit_feature_fade=0.0)
    refit = replace(d, iters=d.iters[:-1] + (50,), refit_mu=1e-3, refit_spacing=8,
                    refit_cycles=2, refit_iters=50)
    pyr = replace(d, refit_mu=1e-2, refit_spacing=8, refit_iters=50, refit_min_size=64,
                  refit_tangential_only=True)
    return {"previous": replace(d, lambda_lap_fine=(), blur_fine=0.7, dirichlet_band=0),
            "default_no_refit": d, "default": FlowParams(), "refit": refit,
            "refit_tangential": replace(refit, refit_tangential_only=True),
            "refit_tangential_1x150": replace(refit, refit_tangential_only=True, refit_cycles=1,
                                              refit_iters=150),
            "refit_pyramid": pyr,
            "refit_pyramid16": replace(pyr, refit_min_size=16),
            "refit_pyramid_fine100": replace(pyr, refit_iters=100),
            "refit_pyramid16_fine100": replace(pyr, refit_min_size=16, refit_iters=100),
            "refit_pyramid_nofine": replace(pyr, refit_max_size=256),
            "refit_pyramid_tp_c2": replace(pyr, refit_prior="thinplate", refit_mu=3e-2,
                                           refit_cycles=2),
            "refit_pyramid_tp_c2_mu1e-2": replace(pyr, refit_prior="thinplate", refit_cycles=2),
            "refit_pyramid_tp_c3": replace(pyr, refit_prior="thinplate", refit_mu=3e-2,
                                           refit_cycles=3),
            "refit_pyramid_tp_c2_fade1": replace(pyr, refit_prior="thinplate", refit_mu=3e-2,
                                                 refit_cycles=2, refit_feature_fade=1.0),
            "refit_pyramid_tp_c2_fade3": replace(pyr, refit_prior="thinplate", refit_mu=3e-2,
                                                 refit_cycles=2, refit_feature_fade=3.0),
            "refit_pyramid_tp_c2_fade6": replace(pyr, refit_prior="thinplate", refit_mu=3e-2,
                                                 refit_cycles=2, refit_feature_fade=6.0)}


def photo_vs_render(seeds, size: int, spp: int, work: str, params: dict,
                    variants=(PIPELINE,)) -> dict:
    """Per view and flow setting: per-class IoU of warp_labels(seg_photo, f) vs seg_render, the
    mean over project_photons.scored_classes (the acceptance definition) and over every class
    present in either map ("all classes"), before and after warping."""
    from mitsuface.camera import Camera
    from mitsuface.detect_landmarks import detect_landmarks, load_rgb8
    from mitsuface.project_photons import (class_iou, mean_class_iou, render_segmentation,
                                           scored_classes, segment_render)
    from mitsuface.segment_face import SEG_CLASSES, segment_face
    from mitsuface.synth import synthesize
    from mitsuface.template import load_template
    from mitsuface import warp_flow as wf
    t = load_template("makehuman")
    rows = []
    warm = False
    for s in seeds:
        cap = Path(work) / f"seed{s:04d}_{size}_{spp}"
        if not (cap / "truth" / "subject.json").is_file():
            synthesize(s, cap, size=size, spp=spp, progress=False)
        views = json.loads((cap / "truth" / "views.json").read_text())
        for v in VIEWS:
            img = load_rgb8(cap / "capture" / f"{v}.jpg")
            cam = Camera.from_json(views[v]["camera"])
            lm = detect_landmarks(img)
            raycast = render_segmentation(t, t.mesh, cam)
            renders = {"raycast": (raycast, "raycast")}
            if any(VARIANTS[k][1] == "segment_face" for k in variants):
                renders["segment_face"] = segment_render(t, t.mesh, cam, "ambient", spp=spp)
            photos = {"template": lambda: segment_face(img, lm, None),
                      "raycast": lambda: segment_face(img, lm, raycast)}
            photo_cache = {}
            for key in variants:
                pk, rk = VARIANTS[key]
                if pk not in photo_cache:
                    photo_cache[pk] = photos[pk]()
                seg_photo = photo_cache[pk]
                seg_render, source = renders[rk]
                scored = scored_classes(seg_photo, seg_render)
                row = {"seed": s, "view": v, "variant": key, "render_source": source,
                       "scored_classes": scored,
                       "before": {"per_class": class_iou(seg_photo, seg_render),
                                  "mean": mean_class_iou(seg_photo, seg_render, scored)}}
                row["before"]["mean_all_classes"] = float(np.mean(list(row["before"]["per_class"].values())))
                for name, prm in params.items():
                    if not warm:  # JIT warm-up
                        wf.compute_flow(seg_photo[:64, :64], seg_render[:64, :64], prm)
                        warm = True
                    t0 = time.perf_counter()
                    f = wf.compute_flow(seg_photo, seg_render, prm)
                    dt = time.perf_counter() - t0
                    warped = wf.warp_labels(seg_photo, f)
                    pc = class_iou(warped, seg_render)
                    row[name] = {"per_class": pc, "mean": mean_class_iou(warped, seg_render, scored),
                                 "mean_all_classes": float(np.mean(list(pc.values()))),
                                 "time_s": dt}
                rows.append(row)
                print(f"seed {s} {v} {key}: mean IoU before {row['before']['mean']:.3f} after "
                      + " ".join(f"{n} {row[n]['mean']:.3f} (all {row[n]['mean_all_classes']:.3f}, "
                                 f"{row[n]['time_s']:.1f} s)" for n in params), flush=True)
    res = {"rows": rows}
    for key in variants:
        rk = [r for r in rows if r["variant"] == key]
        summ = {}
        for name in ("before", *params):
            summ[name] = {"mean_iou": stats([r[name]["mean"] for r in rk]),
                          "mean_iou_all_classes": stats([r[name]["mean_all_classes"] for r in rk]),
                          "per_view_kind": {v: stats([r[name]["mean"] for r in rk if r["view"] == v])
                                            for v in VIEWS},
                          "per_class_median": {c: float(np.median([r[name]["per_class"][c] for r in rk
                                                                   if c in r[name]["per_class"]]))
                                               for c in SEG_CLASSES[1:]
                                               if any(c in r[name]["per_class"] for r in rk)},
                          "per_class_views": {c: sum(c in r[name]["per_class"] for r in rk)
                                              for c in SEG_CLASSES[1:]}}
            if name != "before":
                summ[name]["time_s"] = stats([r[name]["time_s"] for r in rk])
        res[key] = summ
    res["note"] = ("mean IoU = mean over project_photons.scored_classes: every non-background "
                   "class present in Seg(I^R) or Seg(I^S) (one map lacking it scores 0); the closed "
                   "mouth's lip line is not inner_mouth in either map (segment_face.merge_thin_mouth, "
                   "part of the class definition since 2026-12-13; before, a 1-px inner_mouth sliver "
                   "was excluded by a 3-px-thickness rule). mean_iou_all_classes is now the same "
                   "number. Render = neutral template from the truth camera (the aligned pose). "
                   f"Pipeline variant: {PIPELINE}")
    return res


def main(argv=None) -> int:
    from mitsuface.cli import _parse_seeds
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="1-5")
    ap.add_argument("--size", type=int, default=512)
    ap.add_argument("--spp", type=int, default=16)
    ap.add_argument("--fields", type=int, default=4, help="random fields per kind in (a)")
    ap.add_argument("--max-px", type=float, default=25.0, help="max |g| in (a), pixels")
    ap.add_argument("--skip", choices=("known", "photo"), default=None,
                    help="skip one part; the other part's results already in --out are kept")
    ap.add_argument("--work", default="runs/bench/segment_captures")
    ap.add_argument("--variants", default=PIPELINE, help=f"comma list of {sorted(VARIANTS)}")
    ap.add_argument("--out", default="benchmarks/results/warp_flow.json")
    ap.add_argument("--sets", default="previous,default", help=f"comma list of {sorted(param_sets())}")
    ap.add_argument("--photo-key", default="photo_vs_template_render",
                    help="JSON key of part (b) (another key keeps the main entry)")
    args = ap.parse_args(argv)
    import os
    sets = {k: v for k, v in param_sets().items() if k in args.sets.split(",")}
    out = Path(args.out)
    res = json.loads(out.read_text()) if args.skip and out.is_file() else {}
    res.update({"machine": machine(), "size": args.size,
                "load_average_start": os.getloadavg()})
    res.setdefault("params", {}).update({n: dict(p.__dict__) for n, p in sets.items()})
    if args.skip != "known":
        la = os.getloadavg()
        kw = res.setdefault("known_warps", {})      # sets not run this time are kept (--skip)
        if kw.get("max_px", args.max_px) != args.max_px:
            kw.clear()
        kw.update({"max_px": args.max_px,
                   **{n: known_warps(args.size, args.fields, args.max_px, p) for n, p in sets.items()},
                   "timing_note": "times under load (2 cores shared with other jobs)"})
        kw.setdefault("load_average_start_end", {}).update({n: [la, os.getloadavg()] for n in sets})
    if args.skip != "photo":
        la = os.getloadavg()
        res[args.photo_key] = {"seeds": args.seeds, "spp": args.spp,
                               **photo_vs_render(_parse_seeds(args.seeds), args.size, args.spp,
                                                 args.work, sets, tuple(args.variants.split(","))),
                               "load_average_start_end": [la, os.getloadavg()]}
    res["load_average_end"] = os.getloadavg()
    res["peak_rss_mib"] = peak_rss_mib()
    print(f"wrote {write_json(args.out, res)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
