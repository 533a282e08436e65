"""``robofmu build``: the model sources turned into FMI 2.0 Co-Simulation FMUs with pythonfmu.

* :mod:`.sources`: which FMUs there are (the shipped plant/, observer/, controller/ modules
  and their variants);
* :mod:`.pack`: what one FMU contains (its script, the modules it imports, the manifest);
* :mod:`.shim` with ``fmi_shim.c``: the C shim in front of pythonfmu's binary that reports
  a Python exception as fmi2Error;
* :mod:`.native`: compiling robofmu's small C libraries into the user cache.

An FMU is rebuilt when it is missing or its manifest's digest differs from the one its
sources would give now (sources, packed modules, shim source, pythonfmu version, build
format): a content hash, not file times.
"""
from __future__ import annotations

import fcntl
import os
import tempfile
from pathlib import Path

from .pack import MANIFEST, build_fmu, manifest, packed_package_name, read_manifest
from .sources import ModelSource, model_names, model_sources
from .shim import SHIM_SOURCE

__all__ = ["ModelSource", "build_all", "build_fmu", "ensure_built", "model_names", "model_sources",
           "packed_package_name", "read_manifest", "stale_fmus", "MANIFEST"]


def build_all(out_dir: Path, shim: bool = True, sources: list[ModelSource] | None = None) -> list[Path]:
    """Build every FMU (or ``sources``) into ``out_dir``. Each FMU is built in a scratch folder
    and moved into place with ``os.replace``, so a reader never sees a half-written FMU."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    built = []
    with tempfile.TemporaryDirectory(prefix=".build_", dir=out_dir) as tmp:
        shim_so = None
        if shim:
            from .shim import compile_shim

            shim_so = compile_shim(Path(tmp))
        for source in (model_sources() if sources is None else sources):
            fmu = build_fmu(source, Path(tmp), shim_so, SHIM_SOURCE)
            final = out_dir / fmu.name
            os.replace(fmu, final)
            built.append(final)
    return built


def stale_fmus(out_dir: Path) -> list[str]:
    """Models whose FMU in ``out_dir`` is missing or was built from other contents than its
    sources give now. An FMU built without the shim (``--no-shim``) is judged as such."""
    stale = []
    for source in model_sources():
        fmu = Path(out_dir) / f"{source.name}.fmu"
        built = read_manifest(fmu) if fmu.is_file() else None
        shimmed = built is None or built.get("shim") is not None
        if built is None or built.get("digest") != manifest(source, SHIM_SOURCE if shimmed else None)["digest"]:
            stale.append(source.name)
    return stale


def ensure_built(out_dir: Path) -> list[str]:
    """Build the FMUs that are stale (:func:`stale_fmus`); returns their names.

    An exclusive lock on ``out_dir/.build.lock`` keeps concurrent runs (a sweep's workers,
    parallel test sessions) from building over each other.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    with open(out_dir / ".build.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        stale = stale_fmus(out_dir)
        if stale:
            wanted = set(stale)
            build_all(out_dir, sources=[s for s in model_sources() if s.name in wanted])
        return stale
