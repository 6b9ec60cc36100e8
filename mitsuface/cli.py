"""Command-line interface: a thin layer over :mod:`mitsuface.pipeline` and the stage modules.

Every user-facing error (:class:`~mitsuface.errors.InputError`, :class:`~mitsuface.errors.SetupError`)
is printed as one line ``mitsuface: error: ...`` and exits with code 2.
"""
from __future__ import annotations

import argparse
import json
import os
import sys

from mitsuface.errors import InputError, SetupError


def _parse_expressions(items) -> dict:
    """``["jawOpen=0.8", "eyeBlinkLeft=1"]`` → ``{"jawOpen": 0.8, ...}`` (names checked later)."""
    out = {}
    for item in items or []:
        name, sep, value = item.partition("=")
        if not sep or not name:
            raise InputError(f"--expression '{item}': expected NAME=WEIGHT, e.g. jawOpen=0.8")
        try:
            w = float(value)
        except ValueError:
            raise InputError(f"--expression '{item}': weight '{value}' is not a number") from None
        if not -2.0 <= w <= 2.0:
            raise InputError(f"--expression '{item}': weight {w} outside [-2, 2]")
        out[name] = w
    return out


def cmd_template_info(args) -> int:
    from mitsuface.template import load_template, template_info
    info = template_info(load_template(args.template))
    if args.json:
        print(json.dumps(info, indent=2))
        return 0
    print(f"template {info['name']}: {info['n_vertices']} vertices, {info['n_faces']} faces")
    print("regions: " + ", ".join(f"{k} ({v})" for k, v in info["regions"].items()))
    print(f"identity basis: {info['n_identity']} targets; expressions: {info['n_expressions']}")
    print("joints: " + ", ".join(info["joints"]))
    return 0


def cmd_render(args) -> int:
    from mitsuface.pipeline import render_template
    path = render_template(template=args.template, expressions=_parse_expressions(args.expression),
                           yaw_deg=args.yaw, pitch_deg=args.pitch, lighting=args.lighting,
                           out=args.out, size=args.size, spp=args.spp, seed=args.seed,
                           envmap=args.envmap)
    print(f"wrote {path}")
    return 0


def cmd_demo(args) -> int:
    from mitsuface.pipeline import demo
    out = demo(args.out, size=args.size, spp=args.spp)
    print(f"demo results are in {out} (refinement report: {out}/report.html)")
    return 0


def cmd_fetch_assets(args) -> int:
    from mitsuface.assets import fetch_all
    for k, v in fetch_all().items():
        print(f"{k}: {v}")
    return 0


def cmd_synth(args) -> int:
    from mitsuface.synth import parse_views, synthesize
    out = synthesize(args.seed, args.out, template=args.template, views=parse_views(args.views),
                     lighting=args.lighting, expression=_parse_expressions(args.expression),
                     stereo=args.stereo, with_depth_scan=args.depth_scan, size=args.size,
                     spp=args.spp, backdrop=args.background)
    print(f"wrote {out}/capture and {out}/truth")
    return 0


def _parse_seeds(text: str) -> list:
    seeds = []
    for part in text.split(","):
        a, sep, b = part.strip().partition("-")
        try:
            lo, hi = int(a), int(b) if sep else int(a)
        except ValueError:
            raise InputError(f"--seeds '{text}': expected e.g. 1-20 or 1,4,7") from None
        if hi < lo:
            raise InputError(f"--seeds '{text}': empty range {lo}-{hi}")
        seeds.extend(range(lo, hi + 1))
    return seeds


def cmd_synth_set(args) -> int:
    from pathlib import Path
    from tqdm import tqdm
    from mitsuface.synth import parse_views, synthesize
    seeds, views = _parse_seeds(args.seeds), parse_views(args.views)
    root = Path(args.out)
    done = 0
    for seed in tqdm(seeds, desc="subjects", unit="subject"):
        dest = root / f"seed{seed:04d}"
        if (dest / "truth" / "subject.json").is_file():
            continue  # resumable: finished subjects are kept
        synthesize(seed, dest, template=args.template, views=views, lighting=args.lighting,
                   size=args.size, spp=args.spp, backdrop=args.background, progress=False)
        done += 1
    print(f"{len(seeds)} subjects in {root} ({done} new)")
    return 0


def _scan_aligned(r: dict) -> str:
    """The ``*_scan_aligned`` pose errors of one view (evaluate.pose_record), as a line suffix."""
    if "rotation_error_deg_scan_aligned" not in r:
        return ""
    return (f"; in the scan-to-mesh frame {r['rotation_error_deg_scan_aligned']:.2f} deg, "
            f"{r['translation_error_mm_scan_aligned']:.1f} mm, {r['position_error_mm_scan_aligned']:.1f} mm")


def cmd_evaluate(args) -> int:
    from pathlib import Path
    from mitsuface.evaluate import evaluate_cli
    truth = Path(args.truth)
    if (truth / "truth").is_dir():
        truth = truth / "truth"
    if args.pred is None and args.run is None:
        raise InputError("evaluate: give --pred MESH and/or --run RUN")
    run = None
    if args.run is not None:
        from mitsuface.evaluate import evaluate_run
        run = evaluate_run(args.run, truth)
        if args.pred is None:
            if args.json:
                print(json.dumps({"alignment": run}, indent=2))
                return 0
            head = ("head.ply" if (run.get("head_gauge") or {}).get("head") == "head.ply"
                    else "the fitted head")
            for v, r in run["views"].items():
                line = (f"{v}: rotation {r['rotation_error_deg']:.2f} deg, translation "
                        f"{r['translation_error_mm']:.1f} mm, camera centre {r['position_error_mm']:.1f} mm")
                if "translation_error_mm_head_aligned" in r:
                    line += (f"; relative to {head} {r['rotation_error_deg_head_aligned']:.2f} deg, "
                             f"{r['translation_error_mm_head_aligned']:.1f} mm, "
                             f"{r['position_error_mm_head_aligned']:.1f} mm")
                line += _scan_aligned(r)
                print(line)
            bb = run.get("before_bundle")
            if bb is not None:
                for v, r in bb["views"].items():
                    line = (f"{v} before the bundle adjustment: rotation {r['rotation_error_deg']:.2f} deg, "
                            f"translation {r['translation_error_mm']:.1f} mm")
                    if "translation_error_mm_head_aligned" in r:
                        line += (f"; relative to the fitted head {r['rotation_error_deg_head_aligned']:.2f} deg, "
                                 f"{r['translation_error_mm_head_aligned']:.1f} mm")
                    print(line)
            fb = run.get("first_bundle")
            if fb is not None:   # the bundle before the head fit's second pass re-bundled it
                for v, r in fb["views"].items():
                    line = (f"{v} first bundle (before the head fit's second pass): rotation "
                            f"{r['rotation_error_deg']:.2f} deg, camera centre {r['position_error_mm']:.1f} mm")
                    if "position_error_mm_head_aligned" in r:
                        line += (f"; relative to {head} {r['rotation_error_deg_head_aligned']:.2f} deg, "
                                 f"{r['position_error_mm_head_aligned']:.1f} mm")
                    line += _scan_aligned(r)
                    print(line)
            ref = run.get("refined")
            if ref is not None:
                for v, r in ref["views"].items():
                    line = f"refined {v} (refine_{ref['outer']}): rotation {r['rotation_error_deg']:.2f} deg, camera centre {r['position_error_mm']:.1f} mm"
                    if "rotation_error_deg_head_aligned" in r:
                        line += (f"; relative to the refined head {r['rotation_error_deg_head_aligned']:.2f} deg, "
                                 f"{r['translation_error_mm_head_aligned']:.1f} mm, "
                                 f"{r['position_error_mm_head_aligned']:.1f} mm")
                    line += _scan_aligned(r)
                    print(line)
            return 0
    res = evaluate_cli(args.pred, truth, pred_albedo=args.pred_albedo,
                       pred_landmarks=args.pred_landmarks, heatmap_png=args.heatmap)
    if run is not None:
        res["alignment"] = run
    if args.json:
        print(json.dumps(res, indent=2))
        return 0
    g = res["geometry"]
    print(f"scan-to-mesh (face crop): median {g['median_mm']:.3f} mm, mean {g['mean_mm']:.3f} mm, "
          f"p95 {g['p95_mm']:.3f} mm")
    for name, r in (g.get("regions") or {}).items():
        if r.get("n"):
            print(f"  {name:13s} median {r['median_mm']:.3f} mm  mean {r['mean_mm']:.3f} mm")
    gv = res.get("geometry_visible")
    if gv is not None:
        print(f"visible surface only ({100 * gv['visible_fraction_of_crop']:.0f} % of the face crop "
              f"seen by a truth camera): median {gv['median_mm']:.3f} mm, mean {gv['mean_mm']:.3f} mm, "
              f"p95 {gv['p95_mm']:.3f} mm")
        for name, r in (gv.get("regions") or {}).items():
            if r.get("n"):
                print(f"  {name:13s} median {r['median_mm']:.3f} mm  mean {r['mean_mm']:.3f} mm")
    if "texture" in res:
        tx = res["texture"]
        print(f"albedo: CIEDE2000 mean {tx['delta_e2000_mean']:.2f}, PSNR {tx['psnr_db']:.2f} dB")
    return 0


def cmd_align(args) -> int:
    from mitsuface.pipeline import align_capture
    if args.max_size is not None and args.max_size < 0:
        raise InputError(f"--max-size {args.max_size}: expected a size in px (0: no limit)")
    if args.profile_gate < 0:
        raise InputError(f"--profile-gate {args.profile_gate:g}: expected an angle in degrees (0: off)")
    s = align_capture(args.capture, args.out, template=args.template, iters=args.iters,
                      refine=args.refine, dense=not args.no_dense, max_size=args.max_size,
                      bundle=not args.no_bundle, profile_gate_deg=args.profile_gate,
                      profile_regauge=args.profile_regauge == "on", head_fit=not args.no_head_fit,
                      profile_replace=args.profile_replace == "on")
    print(f"aligned {len(s['views'])} view(s) ({', '.join(s['views'])}) into {args.out}")
    b = s.get("bundle") or {}
    if "skipped" in b:
        print(f"bundle adjustment skipped: {b['skipped']}")
    elif b:
        gate = b.get("profile_gate") or {}
        out = [f"{v} {d:.1f} deg from the front turned by 90 deg"
               for v, d in (gate.get("angles_deg") or {}).items() if v not in b["views"]]
        print(f"bundle adjustment of {', '.join(b['views'])}"
              + (f" (left out: {'; '.join(out)})" if out else ""))
    return 0


def cmd_surrogate(args) -> int:
    from mitsuface.project_photons import surrogate_capture
    res = surrogate_capture(args.capture, args.run, texture_size=args.texture_size, p=args.p,
                            warp=not args.no_warp, laplace=not args.no_laplace,
                            template=args.template)
    for view, r in res.items():
        print(f"{view}: error: {r['error']}" if "error" in r else
              f"{view}: mean IoU {r['mean_iou_before']} -> {r['mean_iou_after']}, flow "
              f"{r['flow_s']:.1f} s, projection {r['projection_s']:.1f} s")
    print(f"surrogate textures are in {args.run}/surrogate")
    return 1 if any("error" in r for r in res.values()) else 0


def cmd_refine(args) -> int:
    from mitsuface.refine_run import load_config, refine_capture
    for name in ("outer", "iters"):
        v = getattr(args, name)
        if v is not None and v < (1 if name == "outer" else 0):
            raise InputError(f"--{name} {v}: expected {'>= 1' if name == 'outer' else '>= 0'}")
    cfg = load_config(args.config, outer=args.outer, iters=args.iters)
    s = refine_capture(args.capture, args.out, cfg, resume=args.resume, align_run=args.align_run)
    v = s["validity"]
    print(f"refined {args.capture} into {args.out}: {s['outer']} outer iteration(s), views "
          f"{', '.join(s['views'])}; {s['s_per_iter_median']} s/iteration, peak {s['peak_rss_mib']} MiB; "
          f"{v['flipped_triangles']} flipped triangles, {v['new_self_intersecting_pairs']} new "
          f"self-intersecting pairs, {v.get('self_intersecting_pairs_within_parts', '?')} within one "
          f"part (a surface crossing itself); final mesh {args.out}/{s['final_mesh']}")
    return 0


def cmd_landmarks(args) -> int:
    from mitsuface.detect_landmarks import detect_landmarks, draw_landmarks, load_rgb8
    lm = detect_landmarks(args.image, model=args.model)
    if lm is None:
        print(f"mitsuface: landmarks: no face found in '{args.image}'", file=sys.stderr)
        return 2
    if args.overlay:
        from mitsuface.imageio import save_png_srgb8
        try:
            save_png_srgb8(args.overlay, draw_landmarks(load_rgb8(args.image), lm))
        except OSError as exc:
            raise InputError(f"--overlay '{args.overlay}': cannot write ({exc.strerror or exc})") from None
    if args.json:
        print(json.dumps({"image": str(args.image), **lm.to_dict()}))
        return 0
    print(f"{args.image}: {len(lm.xy)} landmarks ({lm.width}x{lm.height}); nose tip at "
          f"({lm.xy[1, 0]:.1f}, {lm.xy[1, 1]:.1f}) px" + (f"; overlay {args.overlay}" if args.overlay else ""))
    return 0


def cmd_segment(args) -> int:
    from mitsuface.segment_face import segment_image
    out = segment_image(args.image, args.out, prior_png=args.prior, colour=args.colour)
    print(f"wrote {', '.join(str(o) for o in out)}")
    return 0


class _Parser(argparse.ArgumentParser):
    """argparse with the house error format: one line ``mitsuface: error: ...``, exit code 2."""

    def error(self, message):
        self.exit(2, f"mitsuface: error: {self.prog}: {message} (see '{self.prog} --help')\n")


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(
        prog="mitsuface",
        description="Animatable, de-lit, personalized facial avatars from a few photos "
                    "(Mitsuba 3 / Dr.Jit, CPU).")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True

    t = sub.add_parser("template", help="inspect the template head")
    tsub = t.add_subparsers(dest="template_command", metavar="SUBCOMMAND")
    tsub.required = True
    ti = tsub.add_parser("info", help="counts, regions, identity basis, expressions, joints")
    ti.add_argument("--template", default="makehuman",
                    help="'makehuman' (default) or a folder with an ICT-FaceKit model")
    ti.add_argument("--json", action="store_true", help="print JSON")
    ti.set_defaults(func=cmd_template_info)

    r = sub.add_parser("render", help="render the template head")
    r.add_argument("--template", default="makehuman")
    r.add_argument("--expression", action="append", metavar="NAME=W",
                   help="expression blendshape weight (repeatable), e.g. jawOpen=0.8")
    r.add_argument("--yaw", type=float, default=0.0, help="camera yaw in degrees (0 = front, "
                   "positive = subject's left)")
    r.add_argument("--pitch", type=float, default=0.0, help="camera pitch in degrees")
    r.add_argument("--lighting", choices=("sh", "env", "ambient"), default="sh")
    r.add_argument("--envmap", default=None, help="HDR environment map (EXR) for --lighting env "
                   "(default: the built-in procedural studio environment)")
    r.add_argument("--size", type=int, default=512, help="image width and height in pixels")
    r.add_argument("--spp", type=int, default=64, help="samples per pixel")
    r.add_argument("--seed", type=int, default=0)
    r.add_argument("--out", required=True, help="output image: .png (sRGB) or .exr (linear)")
    r.set_defaults(func=cmd_render)

    d = sub.add_parser("demo", help="run the embedded demo and print where the results are")
    d.add_argument("--out", default="runs/demo")
    d.add_argument("--size", type=int, default=384)
    d.add_argument("--spp", type=int, default=32)
    d.set_defaults(func=cmd_demo)

    sy = sub.add_parser("synth", help="synthetic capture with exact ground truth")
    sy.add_argument("--seed", type=int, required=True)
    sy.add_argument("--out", required=True, help="new folder (never overwritten)")
    sy.add_argument("--template", default="makehuman",
                    help="truth source: 'makehuman' or an ICT-FaceKit folder")
    sy.add_argument("--views", default="front,left45,right45,left90,right90")
    sy.add_argument("--lighting", choices=("sh", "env", "studio"), default="env")
    sy.add_argument("--background", choices=("plain", "cluttered"), default="plain")
    sy.add_argument("--expression", action="append", metavar="NAME=W")
    sy.add_argument("--stereo", action="store_true", help="also a dual-camera second image per view")
    sy.add_argument("--depth-scan", action="store_true", help="also a rough front depth scan")
    sy.add_argument("--size", type=int, default=1024)
    sy.add_argument("--spp", type=int, default=96)
    sy.set_defaults(func=cmd_synth)

    ss = sub.add_parser("synth-set", help="many synthetic subjects (resumable)")
    ss.add_argument("--seeds", required=True, help="e.g. 1-20 or 1,5,9")
    ss.add_argument("--out", required=True)
    ss.add_argument("--template", default="makehuman")
    ss.add_argument("--views", default="front,left45,right45,left90,right90")
    ss.add_argument("--lighting", choices=("sh", "env", "studio"), default="env")
    ss.add_argument("--background", choices=("plain", "cluttered"), default="plain")
    ss.add_argument("--size", type=int, default=1024)
    ss.add_argument("--spp", type=int, default=96)
    ss.set_defaults(func=cmd_synth_set)

    ev = sub.add_parser("evaluate", help="scan-to-mesh error (NoW-style) and albedo error")
    ev.add_argument("--pred", default=None, help="predicted mesh (PLY/OBJ, metres)")
    ev.add_argument("--run", default=None, help="an 'align' run folder: per-view pose and "
                    "segmentation errors; a 'refine' run folder: those of its alignment and "
                    "the errors of its final (refined) cameras")
    ev.add_argument("--truth", required=True, help="synthetic subject folder (or its truth/)")
    ev.add_argument("--pred-albedo", default=None, help="predicted albedo (EXR/PNG, same UVs)")
    ev.add_argument("--pred-landmarks", default=None,
                    help="JSON list of the prediction's 3-D landmarks (truth order)")
    ev.add_argument("--heatmap", default=None, help="write an error heat map PNG here")
    ev.add_argument("--json", action="store_true")
    ev.set_defaults(func=cmd_evaluate)

    lmp = sub.add_parser("landmarks", help="MediaPipe face landmarks (478 points) of a photo")
    lmp.add_argument("image", help="photo (JPEG/PNG; EXIF orientation is applied)")
    lmp.add_argument("--json", action="store_true", help="print the landmarks as JSON")
    lmp.add_argument("--model", default=None, help="a FaceLandmarker .task file "
                     "(default: the pinned face_landmarker.task)")
    lmp.add_argument("--overlay", default=None, metavar="OUT.png",
                     help="write the photo with the landmarks drawn on it")
    lmp.set_defaults(func=cmd_landmarks)

    sg = sub.add_parser("segment", help="face segmentation (§4.2 classes) of a photo or render")
    sg.add_argument("image", help="photo or render (JPEG/PNG)")
    sg.add_argument("--out", required=True, metavar="OUT.png", help="label PNG (0..9, SEG_CLASSES)")
    sg.add_argument("--prior", default=None, metavar="PRIOR.png",
                    help="prior label PNG (e.g. the aligned template's segmentation); used "
                         "when no face is found")
    sg.add_argument("--colour", action="store_true", help="also write OUT_colour.png")
    sg.set_defaults(func=cmd_segment)

    al = sub.add_parser("align", help="rigid camera alignment and SH lighting of a capture (§4.1)",
                        description="Rigid camera alignment and SH lighting of a capture (§4.1). "
                        "With second images <view>_stereo.jpg and cameras.json \"stereo\": "
                        "{\"baseline_m\": B} (a dual camera; mitsuface synth --stereo) the head "
                        "and cameras also get their metric scale (identity.json \"scale\") and each "
                        "camera its view's stereo depth (metric_scale.json).")
    al.add_argument("capture", help="synthetic subject folder, its capture/, or images + cameras.json")
    al.add_argument("--out", required=True, help="run folder (resumed if unfinished, never overwritten)")
    al.add_argument("--template", default="makehuman")
    al.add_argument("--iters", type=int, default=0, help="sliding refinement iterations (0: joint landmark fit only)")
    al.add_argument("--refine", choices=("none", "crossview"), default="none",
                    help="pose refinement after the joint fit: crossview = slide each view on "
                         "another view's projected texture (README: alignment)")
    al.add_argument("--no-dense", action="store_true",
                    help="skip the landmark-free region alignment after the joint landmark fit "
                         "(2-3x faster, less accurate at 45 deg; README: alignment)")
    al.add_argument("--no-bundle", action="store_true",
                    help="keep the landmark poses: skip the cross-view bundle adjustment of the "
                         "front and +-45 deg cameras at the end (README: alignment)")
    al.add_argument("--no-head-fit", action="store_true",
                    help="skip moving the head onto the bundle's triangulated structure after the "
                         "bundle adjustment, and the second bundle on that head (head.ply; README: "
                         "'The head fitted to the bundle's structure')")
    from mitsuface.pipeline import PROFILE_GATE_DEG
    al.add_argument("--profile-gate", type=float, default=PROFILE_GATE_DEG, metavar="DEG",
                    help="a profile view joins the bundle adjustment when its camera is within "
                         f"DEG of the bundled front turned by 90 deg (default {PROFILE_GATE_DEG:g}; "
                         "0: profiles keep their own poses; README: 'Profiles in the bundle')")
    from mitsuface.pipeline import PROFILE_REGAUGE
    al.add_argument("--profile-regauge", choices=("on", "off"), default="on" if PROFILE_REGAUGE else "off",
                    help="with profiles in the bundle: keep the front and +-45 deg cameras of the "
                         "three-view bundle and carry the profiles onto them (default "
                         f"{'on' if PROFILE_REGAUGE else 'off'})")
    from mitsuface.pipeline import PROFILE_REPLACE
    al.add_argument("--profile-replace", choices=("on", "off"), default="on" if PROFILE_REPLACE else "off",
                    help="place a profile without landmarks again from the bundled front camera "
                         "turned by 90 deg before the profile gate (default "
                         f"{'on' if PROFILE_REPLACE else 'off'}; README: 'Profiles placed from the prior, "
                         "again')")
    from mitsuface.pipeline import MAX_PHOTO_SIZE
    al.add_argument("--max-size", type=int, default=MAX_PHOTO_SIZE,
                    help=f"align photos larger than this (px, longer side; default {MAX_PHOTO_SIZE}, "
                         "0: any size) from a downscaled copy in OUT/capture/ with scaled intrinsics")
    al.set_defaults(func=cmd_align)

    su = sub.add_parser("surrogate", help="warp each aligned photo and project it into a surrogate texture (§4.2)")
    su.add_argument("capture", help="the capture given to 'mitsuface align'")
    su.add_argument("--run", required=True, help="run folder of 'mitsuface align' (resumed: done views skipped)")
    su.add_argument("--no-warp", action="store_true", help="ablation: project the unwarped photo (f = 0)")
    su.add_argument("--no-laplace", action="store_true", help="ablation: skip the Laplace post-process of f")
    su.add_argument("--p", type=float, default=4.0, help="specular falloff exponent (0: no falloff)")
    su.add_argument("--texture-size", type=int, default=1024)
    su.add_argument("--template", default="makehuman")
    su.set_defaults(func=cmd_surrogate)

    rf = sub.add_parser("refine", help="alignment, surrogate textures and geometry refinement "
                        "over all views (§4.1–4.4), resumable")
    rf.add_argument("capture", help="synthetic subject folder, its capture/, or images + cameras.json")
    rf.add_argument("--out", required=True, help="run folder (new or empty; see --resume)")
    rf.add_argument("--config", default=None, help="stage config TOML (default: scenes/refine.toml)")
    rf.add_argument("--resume", action="store_true", help="continue an unfinished run in --out "
                    "from its last finished stage (same config)")
    rf.add_argument("--outer", type=int, default=None, help="outer iterations (overrides the config)")
    rf.add_argument("--iters", type=int, default=None, help="Adam steps per outer iteration "
                    "(overrides the config)")
    rf.add_argument("--align-run", default=None, help="reuse a finished 'mitsuface align' run "
                    "of this capture instead of aligning again")
    rf.set_defaults(func=cmd_refine)

    f = sub.add_parser("fetch-assets", help="download the MakeHuman data and landmarker model")
    f.set_defaults(func=cmd_fetch_assets)
    return p


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (InputError, SetupError) as exc:
        print(f"mitsuface: error: {exc}", file=sys.stderr)
        return 2
    except BrokenPipeError:  # e.g. `mitsuface template info --json | head`
        try:
            sys.stdout = open(os.devnull, "w")
        except OSError:
            pass
        return 0
    except KeyboardInterrupt:
        print("mitsuface: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
