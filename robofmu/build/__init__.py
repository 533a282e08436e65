"""``robofmu build``: the model sources turned into FMI 2.0 Co-Simulation FMUs with pythonfmu.

* :mod:`.sources`: which FMUs there are (the shipped plant/, observer/, controller/ modules
  and their variants);
* :mod:`.pack`: what one FMU contains (its script, the modules it imports, the manifest);
* :mod:`.shim` with ``fmi_shim.c``: the C shim in front of pythonfmu's binary that reports
  a Python exception as fmi2Error;
* :mod:`.native`: compiling robofmu's small C libraries into the user cache.

An FMU is rebuilt when it is missing or its manifest's digest differs from the one its
sources would give now (sources, packed modules, shim source, pythonfmu version, build
format): a content hash, not file times. A file robofmu did not build (no robofmu manifest
naming that model) is never replaced: :func:`build_all` refuses, :func:`ensure_built` leaves
it (:func:`foreign_fmus`).

A build works in a scratch folder ``.build_*`` inside the FMU folder (removed at the end, also
on an interrupt; one left by a killed build is removed by the next) and moves each finished
FMU into place on its own, so an interrupted build has replaced the FMUs it finished and left
the others as they were. Concurrent builds of one folder take turns (an ``flock`` on the folder
itself: no lock file is left behind).
"""
from __future__ import annotations

import fcntl
import os
from contextlib import contextmanager, nullcontext
from pathlib import Path
from typing import Callable

from ..errors import RobofmuError
from .pack import MANIFEST, build_fmu, content_hash, manifest, packed_package_name, read_manifest
from .sources import ModelSource, model_names, model_sources
from .shim import SHIM_SOURCE

__all__ = ["ModelSource", "build_all", "build_fmu", "content_hash", "ensure_built", "foreign_fmus", "is_own_build",
           "model_names", "model_sources", "packed_package_name", "read_manifest", "stale_fmus", "MANIFEST"]


SCRATCH = ".build_"


def is_own_build(fmu: Path, source: ModelSource) -> bool:
    """Whether ``fmu`` is a build (current or not) of robofmu's model ``source``: its manifest
    names that model and source."""
    built = read_manifest(fmu)
    return built is not None and built.get("model") == source.name and \
        built.get("source") == f"{source.folder}/{source.path.name}"


def _selected(names) -> list[ModelSource]:
    return [s for s in model_sources() if names is None or s.name in set(names)]


def foreign_fmus(out_dir: Path, names=None) -> list[Path]:
    """Files in ``out_dir`` named like robofmu's models (``names``, default all) that are not its
    builds of them: never replaced."""
    return [Path(out_dir) / f"{s.name}.fmu" for s in _selected(names)
            if (Path(out_dir) / f"{s.name}.fmu").exists() and not is_own_build(Path(out_dir) / f"{s.name}.fmu", s)]


def build_all(out_dir: Path, shim: bool = True, sources: list[ModelSource] | None = None,
              on_built: Callable[[Path], None] | None = None, lock: bool = True) -> list[Path]:
    """Build every FMU (or ``sources``) into ``out_dir``; ``on_built(path)`` after each. Each FMU
    is built in a scratch folder and moved into place with ``os.replace``, so a reader never
    sees a half-written FMU (see the module docstring). A file there that robofmu did not build
    is never replaced (a RobofmuError, before anything is built)."""
    from ..cosim.atomic import check_folder, check_output
    from ..cosim.lifetime import reap, scratch_dir

    out_dir = check_folder(out_dir, "--fmus")
    sources = model_sources() if sources is None else sources
    for source in sources:
        check_output(out_dir / f"{source.name}.fmu")
    foreign = foreign_fmus(out_dir, [s.name for s in sources])
    if foreign:
        raise RobofmuError(f"{foreign[0]}: not an FMU robofmu built (no robofmu manifest for its model "
                           f"{foreign[0].stem}); robofmu does not replace it: build into another folder (--out)")
    out_dir.mkdir(parents=True, exist_ok=True)
    built = []
    with _locked(out_dir) if lock else nullcontext(), scratch_dir("", folder=out_dir, prefix=SCRATCH) as tmp:
        reap(out_dir, prefix=SCRATCH)
        legacy = out_dir / ".build.lock"     # the lock file of robofmu before issue 13, left empty
        if legacy.is_file() and not legacy.is_symlink() and legacy.stat().st_size == 0:
            legacy.unlink()
        shim_so = None
        if shim:
            from .shim import compile_shim

            shim_so = compile_shim(tmp)
        for source in sources:
            fmu = build_fmu(source, tmp, shim_so, SHIM_SOURCE)
            final = check_output(out_dir / fmu.name)
            os.replace(fmu, final)
            built.append(final)
            if on_built is not None:
                on_built(final)
    return built


def stale_fmus(out_dir: Path, names=None) -> list[str]:
    """Models (``names``, default all of robofmu's) whose FMU in ``out_dir`` is missing or was
    built from other contents than its sources give now. An FMU built without the shim
    (``--no-shim``) is judged as such; a file robofmu did not build is not stale (it is not
    robofmu's, :func:`foreign_fmus`)."""
    stale = []
    for source in _selected(names):
        fmu = Path(out_dir) / f"{source.name}.fmu"
        if fmu.exists() and not is_own_build(fmu, source):
            continue
        built = read_manifest(fmu) if fmu.is_file() else None
        shimmed = built is None or built.get("shim") is not None
        if built is None or built.get("digest") != manifest(source, SHIM_SOURCE if shimmed else None)["digest"]:
            stale.append(source.name)
    return stale


def ensure_built(out_dir: Path, names=None) -> list[str]:
    """Build the FMUs of ``names`` (default all of robofmu's models) that are stale
    (:func:`stale_fmus`); returns their names.

    An exclusive lock on the folder keeps concurrent runs (a sweep's workers, parallel test
    sessions) from building over each other.
    """
    from ..cosim.atomic import check_folder

    out_dir = check_folder(out_dir, "robofmu's FMU folder")
    out_dir.mkdir(parents=True, exist_ok=True)
    with _locked(out_dir):
        stale = stale_fmus(out_dir, names)
        if stale:
            build_all(out_dir, sources=_selected(stale), lock=False)
        return stale


@contextmanager
def _locked(folder: Path):
    """An exclusive flock on the folder itself (released when the process ends, however)."""
    fd = os.open(folder, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)
