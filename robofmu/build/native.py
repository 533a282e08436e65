"""Compiling robofmu's small C libraries (the FMUs' error shim, the master's hot loop)."""
from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import tempfile
from pathlib import Path

from ..errors import RobofmuError
from ..locations import user_cache


class NativeBuildError(RobofmuError, RuntimeError):
    """No C compiler, a failed compilation, or nowhere to put the library (one line for the CLI)."""


# -ffp-contract=off: no fused multiply-add, so that the C code's arithmetic gives the bits of the
# same operations in Python (the shim's stage inputs, the C loop's extrapolations), also where the
# compiler would fuse by default (aarch64).
FLAGS = ("-shared", "-fPIC", "-O2", "-std=c99", "-ffp-contract=off", "-Wall", "-Wextra")


def compile_c(source: Path, output: Path, what: str) -> Path:
    """``cc FLAGS -o output source -ldl -lm``.

    Raises NativeBuildError (a RobofmuError) if there is no C compiler or the compilation fails.
    """
    compiler = shutil.which("cc") or shutil.which("gcc")
    if compiler is None:
        raise NativeBuildError(f"robofmu needs a C compiler (cc) to build {what}")
    output.parent.mkdir(parents=True, exist_ok=True)
    command = [compiler, *FLAGS, "-o", str(output), str(source), "-ldl", "-lm"]
    result = subprocess.run(command, capture_output=True, text=True)
    if result.returncode != 0:
        first = (result.stderr.strip().splitlines() or ["no message"])[0]
        raise NativeBuildError(f"compiling {what} failed ({' '.join(command)}): {first}")
    return output


def cached_library(source: Path, what: str) -> Path:
    """The compiled ``source``, built once per source content into the user's cache folder
    (:func:`robofmu.locations.user_cache`) and reused (a change of FLAGS builds anew)."""
    digest = hashlib.sha256(source.read_bytes() + " ".join(FLAGS).encode()).hexdigest()[:16]
    home_cache = user_cache()
    # a read-only home (some CI runners, containers) falls back to the temporary folder
    for cache in (home_cache, Path(tempfile.gettempdir()) / f"robofmu-{os.getuid()}"):
        library = cache / f"{source.stem}-{digest}.so"
        if library.is_file():
            return library
        try:
            cache.mkdir(parents=True, exist_ok=True)
            with tempfile.TemporaryDirectory(dir=cache) as tmp:
                built = compile_c(source, Path(tmp) / library.name, what)
                os.replace(built, library)  # atomic: concurrent runs never load a half-written file
            return library
        except OSError:
            continue
    raise NativeBuildError(f"robofmu cannot write {what} to {home_cache} or the temporary folder")
