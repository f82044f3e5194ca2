"""Small helpers shared across the kit: the 'did you mean' hint of the errors that reject an unknown name, and the
atomic file write (temporary name, fsync, rename) that checkpoints, result rows and the expert's tables use."""

from __future__ import annotations

import difflib
import functools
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


@functools.lru_cache(maxsize=1)
def host_id() -> str:
    """What a result row records of the machine that ran it: the CPU (model name, family / model, the widest
    vector unit) and the versions of the libraries an episode's floating point goes through. A closed-loop episode
    is deterministic per seed on one host; on another CPU or library build it can end a step earlier or later
    (docs/evaluation.md), so the reproduction check compares rows exactly only where this string is the same."""
    import platform
    from importlib import metadata

    cpu, fam, mod, flags = platform.processor() or platform.machine(), "", "", set()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            k, _, v = line.partition(":")
            k, v = k.strip(), v.strip()
            if k == "model name":
                cpu = v
            elif k == "cpu family":
                fam = v
            elif k == "model":
                mod = v
            elif k == "flags":
                flags = set(v.split())
                break  # the first core's block is enough
    except OSError:
        pass
    simd = next((f for f in ("avx512f", "avx2", "avx", "sse4_2", "neon", "asimd") if f in flags), "")
    libs = []
    for pkg in ("mujoco", "numpy", "torch"):
        try:
            libs.append(f"{pkg} {metadata.version(pkg)}")
        except metadata.PackageNotFoundError:
            pass
    libc = " ".join(platform.libc_ver()).strip()
    parts = [cpu + (f" (family {fam} model {mod})" if fam else ""), simd, *libs, libc]
    return "; ".join(p for p in parts if p)
