"""Small helpers shared across the kit: the 'did you mean' hint of the errors that reject an unknown name, and the
atomic file write (temporary name, fsync, rename) that checkpoints, result rows and the expert's tables use."""

from __future__ import annotations

import difflib
import os
from collections.abc import Callable, Iterable
from pathlib import Path


def did_you_mean(name: str, valid: Iterable[str]) -> str:
    """The hint " Did you mean 'x'?" with the valid name closest to `name` (difflib), or "" if there is none.

    Meant to sit between an error's first sentence and its list of valid names:
    `f"unknown suite '{s}'.{did_you_mean(s, SUITES)} Valid: {list(SUITES)}"`.
    """
    close = difflib.get_close_matches(str(name), [str(v) for v in valid], n=1, cutoff=0.0)
    return f" Did you mean '{close[0]}'?" if close else ""


def atomic_write(path: Path, writer: Callable[[Path], None]) -> Path:
    """Call `writer(tmp)` on a temporary name beside `path`, then rename it onto `path`.

    If `writer` raises, the temporary file is removed and `path` is untouched.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        writer(tmp)
        with open(tmp, "rb") as f:  # make the bytes durable before the rename makes them visible
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path
