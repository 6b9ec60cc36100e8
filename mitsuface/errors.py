"""Errors raised at the boundary: the CLI prints them as one line and exits with code 2."""


class InputError(ValueError):
    """Bad user input (file, name, value). The message names the thing and the problem."""


class SetupError(RuntimeError):
    """The machine is missing something the project needs (e.g. a working libLLVM)."""
