"""Command-line interface: a thin layer over :mod:`mitsuface.pipeline` and the stage modules.

Every user-facing error (:class:`~mitsuface.errors.InputError`, :class:`~mitsuface.errors.SetupError`)
is printed as one line ``mitsuface: error: ...`` and exits with code 2.
"""
from __future__ import annotations

import argparse
import json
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
    print(f"demo results are in {out}")
    return 0


def cmd_fetch_assets(args) -> int:
    from mitsuface.assets import fetch_all
    for k, v in fetch_all().items():
        print(f"{k}: {v}")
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
    except KeyboardInterrupt:
        print("mitsuface: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
