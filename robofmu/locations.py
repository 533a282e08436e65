"""Where robofmu finds what it ships and where it keeps what it makes.

* **Shipped files** (:func:`shipped`): the FMU sources (``plant``, ``observer``,
  ``controller``), the scenarios (``scenarios``: TOML files and ``reference/`` CSVs) and the
  benchmark FMU's source (``benchmarks``). In the checkout they are top-level folders;
  pyproject.toml maps each to the package ``robofmu._shipped.<folder>``, so an installed
  robofmu (wheel, ``pip install .``) finds its own copy and an editable install finds the
  checkout's, through the import system in both cases.
* **robofmu's FMU folder** (:func:`default_fmu_dir`), where robofmu builds its own FMUs (only
  those a scenario uses, only over files it built itself): ``./fmus`` if that folder exists (a
  checkout, or a folder where you built); else the per-user cache ``$XDG_CACHE_HOME/robofmu/fmus``
  (default ``~/.cache/robofmu/fmus``). ``robofmu build --out DIR`` builds into ``DIR``. A model
  name in a scenario is looked up first in *your* folder (``--fmus DIR``), which robofmu never
  writes into, then in this one (:func:`robofmu.cosim.scenario.fmu_folders`).
* **The user cache** (:func:`user_cache`): compiled C libraries and the default FMUs.
"""
from __future__ import annotations

import importlib.resources
import os
from pathlib import Path

from .errors import RobofmuError

SHIPPED_FOLDERS = ("plant", "observer", "controller", "scenarios", "benchmarks")
MODEL_FOLDERS = ("plant", "observer", "controller")


def shipped(folder: str) -> Path:
    """The shipped folder ``folder`` (one of :data:`SHIPPED_FOLDERS`) as a real directory."""
    if folder not in SHIPPED_FOLDERS:
        raise ValueError(f"{folder!r} is not a shipped folder ({', '.join(SHIPPED_FOLDERS)})")
    try:
        path = Path(str(importlib.resources.files(f"robofmu._shipped.{folder}")))
    except ModuleNotFoundError:
        path = None
    if path is None or not path.is_dir():
        raise RobofmuError(f"robofmu is installed without its {folder}/ folder (package "
                           f"robofmu._shipped.{folder}); reinstall it from a checkout or a wheel")
    return path


def user_cache() -> Path:
    """``$XDG_CACHE_HOME/robofmu`` (default ``~/.cache/robofmu``)."""
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "robofmu"


def default_fmu_dir() -> Path:
    """``./fmus`` if it exists, else ``user_cache()/fmus`` (see the module docstring)."""
    local = Path("fmus")
    return local if local.is_dir() else user_cache() / "fmus"


def fmu_dir(given=None) -> Path:
    """The folder ``robofmu build`` writes into: ``given`` (``--out``) or :func:`default_fmu_dir`."""
    return Path(given) if given else default_fmu_dir()
