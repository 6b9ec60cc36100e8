"""Dr.Jit / Mitsuba back end: choose a working libLLVM and set the Mitsuba variant once.

Measured on Debian 12: Dr.Jit 1.5 finds the system LLVM 15 by itself, ``set_variant`` succeeds,
and the first real render then aborts the process with ``LLVM ERROR: Cannot select: f32 =
fminimum`` (LLVM 16 the same; 14 is refused). LLVM 19 (Debian ``libllvm19``) works. So we never
rely on Dr.Jit's automatic search: :func:`select_llvm` sets ``DRJIT_LIBLLVM_PATH`` to the first
library of a known-good major version, before Dr.Jit is imported.
"""
from __future__ import annotations

import glob
import os
import re

from mitsuface.errors import SetupError

#: Oldest LLVM major version known to render correctly with Dr.Jit 1.5 on this code.
MIN_LLVM_MAJOR = 17
VARIANT = "llvm_ad_rgb"

_CANDIDATE_GLOBS = (
    "/usr/lib/x86_64-linux-gnu/libLLVM.so.*",
    "/usr/lib/x86_64-linux-gnu/libLLVM-*.so",
    "/usr/lib/aarch64-linux-gnu/libLLVM.so.*",
    "/usr/lib/aarch64-linux-gnu/libLLVM-*.so",
    "/usr/lib/llvm-*/lib/libLLVM*.so*",
    "/usr/local/lib/libLLVM*.so*",
    "/opt/homebrew/opt/llvm/lib/libLLVM.dylib",
)

FIX_HINT = ("install Debian's libllvm19 ('sudo apt-get install libllvm19', or 'make setup' as root) "
            "or set MITSUFACE_LIBLLVM=/path/to/libLLVM.so (LLVM >= %d)" % MIN_LLVM_MAJOR)


def limit_blas_threads() -> None:
    """Single-threaded BLAS for numpy and scipy unless the user chose (``OPENBLAS_NUM_THREADS``
    or ``OMP_NUM_THREADS`` set): OpenBLAS's threads compete with Dr.Jit's own pool for the same
    cores, and the (N, 3) @ (3, 3) products of every per-pixel camera transform are where it
    shows: 1M points 62–280 ms with the default threads against 10 ms with one, on the 2-core
    machine while Mitsuba renders; one bundle round of the refinement 66.5 → 43.6 s, the same
    cameras to the last bit (README "Time of the five-view preset, session 24"). Sets
    ``OPENBLAS_NUM_THREADS=1`` (read by every OpenBLAS loaded later: numpy's, scipy's); when
    numpy is already loaded it also limits the BLAS libraries loaded so far at run time with
    ``threadpoolctl``."""
    import sys
    if "OPENBLAS_NUM_THREADS" in os.environ or "OMP_NUM_THREADS" in os.environ:
        return
    os.environ["OPENBLAS_NUM_THREADS"] = "1"   # read by every OpenBLAS loaded from now on
    if "numpy" not in sys.modules:
        return
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:   # a dependency; without it numpy keeps its threads
        return
    threadpool_limits(limits=1, user_api="blas")


def _major(path: str) -> int:
    m = re.search(r"libLLVM[-.]?(?:so\.)?(\d+)", os.path.basename(path))
    if m:
        return int(m.group(1))
    m = re.search(r"llvm-(\d+)", path)
    return int(m.group(1)) if m else 0


def find_llvm() -> str | None:
    """Return the path of a libLLVM of major version >= MIN_LLVM_MAJOR, newest first, or None.

    ``MITSUFACE_LIBLLVM`` (a path) wins over the search when set.
    """
    user = os.environ.get("MITSUFACE_LIBLLVM")
    if user:
        return user if os.path.exists(user) else None
    found = []
    for pattern in _CANDIDATE_GLOBS:
        for p in glob.glob(pattern):
            if os.path.isfile(p) and _major(p) >= MIN_LLVM_MAJOR:
                found.append(p)
    found.sort(key=lambda p: (_major(p), len(p)), reverse=True)
    return found[0] if found else None


def select_llvm() -> str | None:
    """Point Dr.Jit at a known-good libLLVM (sets ``DRJIT_LIBLLVM_PATH``). Returns the path.

    Does nothing if Dr.Jit was already imported (the choice must precede import). Never raises:
    :func:`mitsuba` raises :class:`SetupError` later if no usable LLVM exists.
    """
    path = find_llvm()
    if path is not None:
        os.environ["DRJIT_LIBLLVM_PATH"] = path
    return path


_MI = None


def mitsuba():
    """Import Mitsuba, set the ``llvm_ad_rgb`` variant once and return the module.

    Raises :class:`SetupError` (one line, with the fix) if no working libLLVM is available.
    """
    global _MI
    if _MI is not None:
        return _MI
    path = select_llvm()
    user = os.environ.get("MITSUFACE_LIBLLVM")
    if path is None and user:
        raise SetupError(f"MITSUFACE_LIBLLVM='{user}' does not exist; " + FIX_HINT)
    if path is None:
        raise SetupError("no working libLLVM found for Dr.Jit (LLVM 15/16 crash on render); " + FIX_HINT)
    import drjit as dr  # noqa: F401
    import mitsuba as mi
    try:
        mi.set_variant(VARIANT)
    except Exception as exc:  # pragma: no cover - depends on the machine
        raise SetupError(f"Mitsuba variant {VARIANT} unavailable with {path}: {exc}; " + FIX_HINT) from None
    set_jit_target(os.environ.get("MITSUFACE_JIT_TARGET", "host"))
    _MI = mi
    return mi


#: LLVM code-generation targets for :func:`set_jit_target`: name → (CPU, features, vector width).
#: "host" keeps Dr.Jit's own choice (the machine's CPU and widest vectors).
JIT_TARGETS = {
    "x86-64-v3": ("haswell",
                  "+avx,+avx2,+fma,+f16c,+sse4.2,+sse4.1,+ssse3,+sse3,+sse2,+sse,+popcnt,+bmi,"
                  "+bmi2,+lzcnt,+movbe,-avx512f,-avx512vl,-avx512bw,-avx512dq,-avx512cd,-evex512",
                  8),
}


def set_jit_target(name: str) -> None:
    """Pin the CPU, features and vector width Dr.Jit's LLVM backend compiles kernels for.

    Dr.Jit compiles for the host CPU: on an AVX-512 machine 16-wide vectors, on an AVX2 machine
    8-wide ones, and the two give renders that differ in the last bits (measured in session 32:
    the same 256² render, seed and scene, byte-identical run to run on one machine, differs
    between the host target and "x86-64-v3" on the same AVX-512 machine; mean equal to 7
    digits). The alignment amplifies such differences (README, "Results that depend on the
    machine"). ``name`` "x86-64-v3" compiles for AVX2 + FMA with 8-wide vectors on any x86-64
    machine that has them, so runs on different machines of that class compute the same kernels
    (Embree's ray tracing still picks its own ISA at run time). Set it with the environment
    variable ``MITSUFACE_JIT_TARGET``; call before the first kernel is compiled.
    Raises :class:`SetupError` for an unknown name or a Dr.Jit without the entry point."""
    if name in ("", "host"):
        return
    if name not in JIT_TARGETS:
        raise SetupError(f"MITSUFACE_JIT_TARGET='{name}': unknown target (known: host, "
                         + ", ".join(JIT_TARGETS) + ")")
    import ctypes
    cpu, features, width = JIT_TARGETS[name]
    flags = cpu_info("flags")
    flags = None if flags is None else set(flags.split())
    missing = [f for f in ("avx2", "fma") if flags is not None and f not in flags]
    if missing:   # the kernels would stop the process with an illegal instruction
        raise SetupError(f"MITSUFACE_JIT_TARGET='{name}': this CPU lacks {', '.join(missing)}; "
                         "use 'host'")
    try:
        fn = _drjit_core()._Z19jit_llvm_set_targetPKcS0_j   # jit_llvm_set_target(const char*, const char*, uint32_t)
    except (OSError, AttributeError) as exc:
        raise SetupError(f"MITSUFACE_JIT_TARGET='{name}': this Dr.Jit has no jit_llvm_set_target "
                         f"({exc})") from None
    fn.argtypes = [ctypes.c_char_p, ctypes.c_char_p, ctypes.c_uint32]
    fn.restype = None
    fn(cpu.encode(), features.encode(), width)


def cpu_info(field: str) -> str | None:
    """The first ``field`` line of /proc/cpuinfo ("model name", "flags"), None where there is none."""
    try:
        for line in open("/proc/cpuinfo"):
            if line.split(":", 1)[0].strip() == field:
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return None


def _drjit_core():
    """Dr.Jit's core library (ctypes), for the LLVM target entry points its Python API lacks."""
    import ctypes
    import drjit as dr
    return ctypes.CDLL(os.path.join(os.path.dirname(dr.__file__), "libdrjit-core.so"))


def jit_target() -> dict:
    """The target Dr.Jit's LLVM backend compiles for now: {"cpu", "vector_width"} (None where
    this Dr.Jit does not export the query)."""
    import ctypes
    mitsuba()
    try:
        lib = _drjit_core()
        cpu, width = lib._Z19jit_llvm_target_cpuv, lib._Z21jit_llvm_vector_widthv
    except (OSError, AttributeError):
        return {"cpu": None, "vector_width": None}
    cpu.restype, width.restype = ctypes.c_char_p, ctypes.c_uint32
    return {"cpu": (cpu() or b"").decode(), "vector_width": int(width())}
