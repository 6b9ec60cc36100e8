"""Imported by pytest before the test modules: ``import mitsuface`` first, so its environment
settings (the LLVM library, single-threaded BLAS: :mod:`mitsuface.backend`) hold before numpy
loads, as they do for the command line."""
import mitsuface  # noqa: F401
