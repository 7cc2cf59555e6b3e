"""Optional dependencies: which install extra brings which module, and one way to import them.

A device computer needs only the core install (``pip install handle-acq``): a client, the
coordinator and the operator commands. Analysis, exports, the live view and batch processing
bring heavy packages of their own, so they are extras; a command that needs one says which
extra to install instead of failing with a bare ``ModuleNotFoundError``.
"""

from __future__ import annotations

import importlib
from types import ModuleType

from .errors import MissingExtraError

# top-level module -> the extra that installs it (pyproject.toml's optional-dependencies)
EXTRA_OF_MODULE: dict[str, str] = {
    "pandas": "analysis",
    "matplotlib": "analysis",
    "pyarrow": "export",
    "pynwb": "export",
    "hdmf": "export",
    "foxglove": "live",
    "dask": "dask",
    "distributed": "dask",
    "av": "video",
}


def import_extra(name: str, purpose: str) -> ModuleType:
    """Import module ``name`` (dotted names allowed), or say which extra brings it.

    ``purpose`` completes the sentence "... is needed for PURPOSE" in the error.
    """
    try:
        return importlib.import_module(name)
    except ModuleNotFoundError as exc:
        top = name.split(".")[0]
        if exc.name is None or exc.name.split(".")[0] != top or top not in EXTRA_OF_MODULE:
            raise
        extra = EXTRA_OF_MODULE[top]
        raise MissingExtraError(
            f"{top} is needed for {purpose} and is not installed: pip install 'handle-acq[{extra}]'",
            extra=extra) from exc
