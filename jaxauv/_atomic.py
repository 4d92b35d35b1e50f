"""Whole-or-nothing file writes, shared by the edges and the one core writer (tuning checkpoints).

It imports nothing from the package, so a core module can write a file without
importing the file formats (``jaxauv.io``) that sit at the edge.
"""

from __future__ import annotations

import os


def atomic_write(path, data: str | bytes) -> None:
    """Write a file whole or not at all: a temporary file beside it, then a rename."""
    tmp = f"{os.fspath(path)}.tmp-{os.getpid()}"
    with open(tmp, "wb") as fh:
        fh.write(data.encode() if isinstance(data, str) else data)
    os.replace(tmp, path)
