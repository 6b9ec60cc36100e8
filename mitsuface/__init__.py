"""mitsuface: animatable, de-lit, personalized facial avatars on Mitsuba 3 / Dr.Jit.

Importing the package selects a working libLLVM for Dr.Jit's LLVM backend *before* Dr.Jit
is imported and, unless already set, ``OPENBLAS_NUM_THREADS=1`` before numpy is (see
:mod:`mitsuface.backend`: numpy's BLAS threads only compete with Dr.Jit's). Mitsuba itself is
imported lazily by the stages that render, through :func:`mitsuface.backend.mitsuba`.
"""
from mitsuface.backend import limit_blas_threads as _limit_blas_threads
from mitsuface.backend import select_llvm as _select_llvm

_limit_blas_threads()

__version__ = "0.1.0"

_select_llvm()
