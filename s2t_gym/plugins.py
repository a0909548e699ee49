"""A user's own classes, named ``package.module:Class`` on the command line or in a config."""

from __future__ import annotations

import importlib
from pathlib import Path


def import_named(spec: str) -> object:
    """The object ``Class`` of module ``package.module`` for ``spec`` = ``package.module:Class``.

    Raises ImportError or AttributeError; where the module is a file or folder of the current
    directory that Python's path does not hold (a console script's does not), it says so.
    """
    module_name, _, name = spec.partition(":")
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as error:
        top = module_name.split(".")[0]
        if error.name == top and (Path(f"{top}.py").is_file() or Path(top).is_dir()):
            raise ModuleNotFoundError(
                f"{error}; {top} is in the current folder, which is not on Python's path: "
                "run with PYTHONPATH=. (or install it)",
                name=error.name,
            ) from error
        raise
    return getattr(module, name)
