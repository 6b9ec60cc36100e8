"""The CLI in subprocesses: `template info`, `render`, `--help`, and one-line errors for bad input.

Every user-facing failure must exit with code 2 and print exactly one stderr line starting
``mitsuface: error:``, and must leave an existing output file byte-identical.
"""
import json
import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from mitsuface.cli import build_parser
from mitsuface.imageio import load_image

REPO = Path(__file__).resolve().parents[1]
ICT = REPO.parent / "shared" / "ict-facekit"
SCRIPT = Path(sys.executable).parent / "mitsuface"


def run_cli(*args, cwd=None, env=None, timeout=300):
    """Run ``python -m mitsuface ARGS`` in a fresh process; returns CompletedProcess (text)."""
    e = {k: v for k, v in os.environ.items() if k != "DRJIT_LIBLLVM_PATH"}  # let the child choose
    e.update(env or {})
    return subprocess.run([sys.executable, "-m", "mitsuface", *map(str, args)], cwd=cwd, env=e,
                          capture_output=True, text=True, timeout=timeout)


def assert_one_line_error(p, *words):
    """Exit code 2, exactly one stderr line ``mitsuface: error: ...`` containing ``words``."""
    lines = p.stderr.strip().splitlines()
    assert p.returncode == 2, (p.returncode, p.stderr[-2000:])
    assert len(lines) == 1, p.stderr[-2000:]
    assert lines[0].startswith("mitsuface: error: "), lines[0]
    assert "Traceback" not in p.stderr
    for w in words:
        assert w in lines[0], (w, lines[0])
    return lines[0]


def _check_info(info):
    assert info["n_vertices"] >= 15000
    assert info["n_faces"] > 0
    assert info["n_identity"] >= 20 and len(info["identity_names"]) == info["n_identity"]
    assert info["n_expressions"] == len(info["expression_names"])
    for j in ("jaw", "eye_left", "eye_right", "head", "neck"):
        assert j in info["joints"]
    assert sum(info["regions"].values()) == info["n_faces"]


# ------------------------------------------------------------------------------ template info
def test_template_info_json_makehuman(tmp_path):
    p = run_cli("template", "info", "--json", cwd=tmp_path)
    assert p.returncode == 0, p.stderr
    info = json.loads(p.stdout)
    _check_info(info)
    assert info["name"] == "makehuman"
    assert info["n_expressions"] == 52
    for e in ("jawOpen", "mouthSmileLeft", "mouthSmileRight", "eyeBlinkLeft", "eyeBlinkRight"):
        assert e in info["expression_names"]


def test_template_info_text(tmp_path):
    p = run_cli("template", "info", cwd=tmp_path)
    assert p.returncode == 0, p.stderr
    assert "vertices" in p.stdout and "expressions: 52" in p.stdout and "jaw" in p.stdout


@pytest.mark.skipif(not (ICT / "generic_neutral_mesh.obj").is_file(), reason="ICT-FaceKit not present")
def test_template_info_json_ict(tmp_path):
    p = run_cli("template", "info", "--json", "--template", ICT, cwd=tmp_path)
    assert p.returncode == 0, p.stderr
    info = json.loads(p.stdout)
    _check_info(info)
    assert info["n_expressions"] >= 52 and "jawOpen" in info["expression_names"]


def test_console_script_installed(tmp_path):
    assert SCRIPT.is_file(), f"{SCRIPT} missing: is the package installed (make setup)?"
    p = subprocess.run([str(SCRIPT), "template", "info", "--json"], cwd=tmp_path,
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    assert json.loads(p.stdout)["n_expressions"] == 52


# ------------------------------------------------------------------------------------ render
def test_render_png_and_exr(tmp_path):
    p = run_cli("render", "--yaw", 45, "--lighting", "sh", "--size", 64, "--spp", 4,
                "--out", "tmp/x.png", cwd=tmp_path)
    assert p.returncode == 0, p.stderr
    img = cv2.imread(str(tmp_path / "tmp" / "x.png"), cv2.IMREAD_UNCHANGED)
    assert img is not None and img.shape == (64, 64, 3) and img.dtype == np.uint8
    assert img.max() > 50, "render is black"

    p = run_cli("render", "--expression", "jawOpen=0.8", "--lighting", "ambient", "--size", 64,
                "--spp", 4, "--out", "tmp/x.exr", cwd=tmp_path)
    assert p.returncode == 0, p.stderr
    lin = load_image(tmp_path / "tmp" / "x.exr")
    assert lin.shape == (64, 64, 3) and lin.dtype == np.float32
    assert np.isfinite(lin).all() and lin.max() > 0.05
    assert not list((tmp_path / "tmp").glob("*.tmp")), "temporary files left behind"


# ------------------------------------------------------------------------------------ --help
def _commands():
    """Every command path of the parser, e.g. ('render',), ('template', 'info')."""
    import argparse

    def walk(parser, prefix):
        for a in parser._actions:
            if isinstance(a, argparse._SubParsersAction):
                for name, sub in a.choices.items():
                    yield prefix + (name,)
                    yield from walk(sub, prefix + (name,))
    return [()] + list(walk(build_parser(), ()))


@pytest.mark.parametrize("cmd", _commands(), ids=lambda c: " ".join(c) or "mitsuface")
def test_help(cmd, tmp_path):
    p = run_cli(*cmd, "--help", cwd=tmp_path, timeout=60)
    assert p.returncode == 0, p.stderr
    assert p.stdout.startswith("usage: mitsuface") and p.stderr == ""


# ------------------------------------------------------------------------------- bad input
def _garbage_ict(folder: Path, obj: bytes) -> Path:
    """A folder laid out like ICT-FaceKit whose files are garbage (nothing copied from ICT)."""
    rng = np.random.default_rng(0)
    folder.mkdir()
    (folder / "generic_neutral_mesh.obj").write_bytes(obj)
    (folder / "ict_facekit_deltas.npz").write_bytes(rng.bytes(4096))
    (folder / "vertex_indices.json").write_text("{not json")
    return folder


GARBAGE_OBJ = {
    "binary": np.random.default_rng(1).bytes(8192),
    "ragged": b"v 0 0\nv 1 0 0\nvt 0 0\nf 1/1 2/1 3/1\n",
    "bad-index": b"v 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nf a/b c/d e/f\n",
    "no-faces": b"# empty mesh\nv 0 0 0\n",
    "out-of-range": b"v 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nusemtl M_Face\nf 1/1 2/1 99/1\n",
    "empty": b"",
}


@pytest.mark.parametrize("kind", sorted(GARBAGE_OBJ))
def test_corrupt_ict_obj(kind, tmp_path):
    folder = _garbage_ict(tmp_path / "ict", GARBAGE_OBJ[kind])
    p = run_cli("template", "info", "--template", folder, cwd=tmp_path)
    assert_one_line_error(p, "generic_neutral_mesh.obj")


@pytest.mark.parametrize("args, words", [
    (["template", "info", "--template", "nosuch"], ["nosuch"]),
    (["template", "info", "--template", "missing/folder"], ["missing/folder"]),
    (["template", "info", "--bogus"], ["--bogus"]),
    (["template"], []),
    ([], []),
    (["render", "--size", "abc", "--out", "x.png"], ["--size"]),
    (["render", "--out", "x.jpg"], [".png", ".exr"]),
    (["render", "--out", "x"], [".png"]),
    (["render", "--size", "8", "--out", "x.png"], ["--size"]),
    (["render", "--spp", "0", "--size", "32", "--out", "x.png"], ["--spp"]),
    (["render", "--pitch", "95", "--size", "32", "--out", "x.png"], ["--pitch"]),
    (["render", "--yaw", "nan", "--size", "32", "--out", "x.png"], ["--yaw"]),
    (["render", "--lighting", "sun", "--out", "x.png"], ["--lighting"]),
    (["render", "--lighting", "env", "--envmap", "nofile.exr", "--out", "x.png"], ["nofile.exr"]),
    (["render", "--template", "nosuch", "--out", "x.png"], ["nosuch"]),
])
def test_bad_input_one_line(args, words, tmp_path):
    assert_one_line_error(run_cli(*args, cwd=tmp_path), *words)


def test_missing_and_empty_template_folder(tmp_path):
    assert_one_line_error(run_cli("template", "info", "--template", tmp_path / "nope"), "nope")
    (tmp_path / "empty").mkdir()
    assert_one_line_error(run_cli("template", "info", "--template", tmp_path / "empty"),
                          "generic_neutral_mesh.obj", "missing")


@pytest.mark.parametrize("expr, words", [
    ("jawOpen", ["NAME=WEIGHT"]),
    ("jawOpen=abc", ["abc"]),
    ("=0.5", ["NAME=WEIGHT"]),
    ("jawOpen=", ["not a number"]),
    ("jawOpen=inf", ["outside"]),
    ("jawOpen=5", ["outside"]),
    ("nosuch=1", ["nosuch"]),
])
def test_bad_expression_leaves_output_untouched(expr, words, tmp_path):
    out = tmp_path / "out.png"
    before = b"\x89PNG previous result, must survive"
    out.write_bytes(before)
    p = run_cli("render", "--expression", expr, "--size", 32, "--spp", 1, "--out", out,
                cwd=tmp_path)
    assert_one_line_error(p, *words)
    assert out.read_bytes() == before
    assert sorted(x.name for x in tmp_path.iterdir()) == ["out.png"]


def test_bad_template_leaves_output_untouched(tmp_path):
    folder = _garbage_ict(tmp_path / "ict", GARBAGE_OBJ["binary"])
    out = tmp_path / "out.exr"
    out.write_bytes(b"previous")
    p = run_cli("render", "--template", folder, "--size", 32, "--spp", 1, "--out", out)
    assert_one_line_error(p, "generic_neutral_mesh.obj")
    assert out.read_bytes() == b"previous"


def test_out_is_a_directory(tmp_path):
    (tmp_path / "d.png").mkdir()
    p = run_cli("render", "--size", 32, "--spp", 1, "--out", "d.png", cwd=tmp_path)
    assert_one_line_error(p, "d.png", "directory")


def test_missing_llvm_is_one_line(tmp_path):
    out = tmp_path / "x.png"
    out.write_bytes(b"previous")
    p = run_cli("render", "--size", 32, "--spp", 1, "--out", out,
                env={"MITSUFACE_LIBLLVM": "/nonexistent/libLLVM.so"})
    assert_one_line_error(p, "LLVM")
    assert out.read_bytes() == b"previous"


# ------------------------------------------------------------------------- README commands
def _readme_commands():
    """The ``.venv/bin/mitsuface ...`` and ``tools/*.py`` lines of README.md's sh blocks."""
    text = (REPO / "README.md").read_text()
    cmds, in_sh = [], False
    for line in text.splitlines():
        if line.startswith("```"):
            in_sh = line.strip() == "```sh"
            continue
        line = line.split("#")[0].strip()
        if in_sh and (line.startswith(".venv/bin/mitsuface ") or line.startswith(".venv/bin/python tools/")):
            cmds.append(line)
    return cmds


def test_readme_has_commands():
    cmds = _readme_commands()
    assert any(" render " in c for c in cmds) and any(" template info" in c for c in cmds)


@pytest.mark.parametrize("cmd", _readme_commands())
def test_readme_command_runs(cmd, tmp_path):
    """Each README command runs as written (renders made small by appending overrides)."""
    import shlex
    argv = shlex.split(cmd.replace("../shared/", f"{REPO.parent}/shared/"))
    if "ict-facekit" in cmd and not ICT.is_dir():
        pytest.skip("ICT-FaceKit not present")
    if argv[0] == ".venv/bin/mitsuface":
        argv = [sys.executable, "-m", "mitsuface", *argv[1:]]
        if argv[3] == "render":
            argv += ["--size", "32", "--spp", "1"]        # argparse: the last value wins
        if argv[3] in ("synth", "synth-set"):
            argv += ["--size", "64", "--spp", "1", "--views", "front"]
        if argv[3] == "synth-set":
            argv += ["--seeds", "1-2"]                     # the set's loop, not 20 subjects
        if argv[3] in ("evaluate", "landmarks"):          # needs a capture: make a small one
            capture = argv[argv.index("--truth") + 1] if argv[3] == "evaluate" else \
                argv[4].split("/capture/")[0]
            subprocess.run([sys.executable, "-m", "mitsuface", "synth", "--seed", "1", "--out",
                            capture, "--size", "256", "--spp", "4", "--views", "front"],
                           cwd=tmp_path, check=True, capture_output=True)
    else:
        argv = [sys.executable, str(REPO / argv[1]), *argv[2:], "--size", "32", "--spp", "1",
                "--out", str(tmp_path / "docs")]
    p = subprocess.run(argv, cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, (cmd, p.stderr[-2000:])
