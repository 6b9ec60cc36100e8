"""mitsuface: animatable, de-lit, personalized facial avatars on Mitsuba 3 / Dr.Jit.

Importing the package selects a working libLLVM for Dr.Jit's LLVM backend *before* Dr.Jit
is imported (see :mod:`mitsuface.backend`). Mitsuba itself is imported lazily by the stages
that render, through :func:`mitsuface.backend.mitsuba`.
"""
from mitsuface.backend import select_llvm as _select_llvm

__version__ = "0.1.0"

_select_llvm()
