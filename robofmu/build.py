"""``robofmu build``: turn the model sources into FMI 2.0 Co-Simulation FMUs with pythonfmu.

Each FMU source is one module in ``plant/``, ``observer/`` or ``controller/``
holding one model class. pythonfmu imports an FMU's script by its module name
inside the host process, so several FMUs in one process must not share a
script name: the script is packed as ``robofmu_<folder>_<module>.py``. The
numpy-only package ``robomodels`` (the shared math and the authoring layer)
is packed into every FMU's ``resources/`` under a content-hashed name (see
:func:`packed_package_name`).
"""
from __future__ import annotations

import shutil
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
MODEL_FOLDERS = ("plant", "observer", "controller")
SHARED_PACKAGE = REPO / "robomodels"
DEFAULT_OUT = REPO / "fmus"


@dataclass(frozen=True)
class ModelSource:
    """One FMU to build: a source module, and optionally a variant of its model class.

    A module whose model is sized when built (e.g. the number of links n)
    declares ``FMU_VARIANTS = {"VDCRobot2": {"n_joints": 2}, ...}`` at module
    level; each variant is built as a subclass of the module's model class
    with those class attributes, named after the variant.
    """

    folder: str
    path: Path
    variant: str | None = None
    attributes: tuple[tuple[str, object], ...] = ()

    @property
    def name(self) -> str:
        return self.variant or model_class_name(self.path)

    @property
    def module_name(self) -> str:
        suffix = f"_{self.variant.lower()}" if self.is_subclass else ""
        return f"robofmu_{self.folder}_{self.path.stem}{suffix}"

    @property
    def is_subclass(self) -> bool:
        return bool(self.variant) and self.variant != model_class_name(self.path)

    def script_text(self) -> str:
        text = self.path.read_text()
        if not self.is_subclass:
            return text
        body = "".join(f"    {k} = {v!r}\n" for k, v in self.attributes)
        return (f"{text}\n\nclass {self.variant}({model_class_name(self.path)}):\n"
                f"    \"\"\"{self.variant}: built variant of {model_class_name(self.path)}.\"\"\"\n{body}")


def _variants(path: Path) -> dict[str, dict]:
    import ast

    for node in ast.parse(path.read_text()).body:
        if (isinstance(node, ast.Assign) and len(node.targets) == 1
                and getattr(node.targets[0], "id", None) == "FMU_VARIANTS"):
            return ast.literal_eval(node.value)
    return {}


def model_sources(repo: Path = REPO) -> list[ModelSource]:
    """Every FMU to build, in a stable order."""
    sources = []
    for folder in MODEL_FOLDERS:
        for path in sorted((repo / folder).glob("*.py")):
            if path.name.startswith("_"):
                continue
            variants = _variants(path)
            if not variants:
                sources.append(ModelSource(folder, path))
            for variant, attributes in variants.items():
                sources.append(ModelSource(folder, path, variant, tuple(sorted(attributes.items()))))
    return sources


def packed_package_name(model: str) -> str:
    """The name ``robomodels`` gets inside one FMU: ``robomodels_<model>_<hash of its sources>``.

    Python caches modules by name, process-wide, and pythonfmu imports an FMU's
    code from the folder the host extracted it to. Under a name of its own an
    FMU never picks up a copy the host process imported before: the master's
    own ``robomodels``, another robofmu version's, or another FMU's copy whose
    folder the host has deleted since (``fmpy.simulate_fmu`` removes its
    extraction folder after each run).
    """
    import hashlib

    digest = hashlib.sha256()
    for path in sorted(SHARED_PACKAGE.glob("*.py")):
        digest.update(path.name.encode() + b"\0" + path.read_bytes())
    return f"robomodels_{model.lower()}_{digest.hexdigest()[:12]}"


def _script_with_packed_imports(text: str, package: str) -> str:
    """Point the model script's ``robomodels`` imports at the packed copy (the package
    itself imports its modules relatively, so only the script needs this)."""
    import re

    return re.sub(r"^(\s*)(from|import)\s+robomodels\b", rf"\1\2 {package}", text, flags=re.MULTILINE)


def build_fmu(source: ModelSource, out_dir: Path, shim_so: Path | None) -> Path:
    """Build one FMU into ``out_dir``; returns the FMU path (named after the model class)."""
    from pythonfmu.builder import FmuBuilder

    package = packed_package_name(source.name)
    with tempfile.TemporaryDirectory(prefix="robofmu_build_") as tmp:
        shutil.copytree(SHARED_PACKAGE, Path(tmp) / package,
                        ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
        script = Path(tmp) / f"{source.module_name}.py"
        script.write_text(_script_with_packed_imports(source.script_text(), package))
        # The builder imports the script (to read its variables) with the script's folder on
        # sys.path, where the packed copy sits too.
        fmu = FmuBuilder.build_FMU(script, dest=out_dir, project_files=[Path(tmp) / package])
        for name in [m for m in sys.modules if m == source.module_name or m.startswith(package)]:
            sys.modules.pop(name)
        if str(Path(tmp)) in sys.path:
            sys.path.remove(str(Path(tmp)))
    if shim_so is not None:
        from .fmi_shim import install_error_shim

        install_error_shim(Path(fmu), shim_so)
    return Path(fmu)


def build_all(out_dir: Path = DEFAULT_OUT, shim: bool = True) -> list[Path]:
    """Build every FMU into ``out_dir``. Each FMU is built in a scratch folder and moved
    into place with ``os.replace``, so a reader never sees a half-written FMU."""
    import os

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    built = []
    with tempfile.TemporaryDirectory(prefix=".build_", dir=out_dir) as tmp:
        shim_so = None
        if shim:
            from .fmi_shim import compile_shim

            shim_so = compile_shim(Path(tmp))
        for source in model_sources():
            fmu = build_fmu(source, Path(tmp), shim_so)
            final = out_dir / fmu.name
            os.replace(fmu, final)
            built.append(final)
    return built


def ensure_built(out_dir: Path = DEFAULT_OUT) -> list[str]:
    """Build the FMUs if any is missing or out of date; returns the names that were stale.

    An exclusive lock on ``out_dir/.build.lock`` keeps concurrent runs (a sweep's
    workers, parallel test sessions) from building over each other.
    """
    import fcntl

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    with open(out_dir / ".build.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        stale = stale_fmus(out_dir)
        if stale:
            build_all(out_dir)
        return stale


def model_class_name(path: Path) -> str:
    """The FMU's name: the model class defined in a source module (read, not imported)."""
    import ast

    tree = ast.parse(path.read_text())
    classes = [node.name for node in tree.body if isinstance(node, ast.ClassDef)]
    return classes[-1]


def model_names(repo: Path = REPO) -> list[str]:
    return [source.name for source in model_sources(repo)]


def stale_fmus(out_dir: Path = DEFAULT_OUT) -> list[str]:
    """Models whose FMU is missing in ``out_dir`` or older than a source it is built from."""
    newest_shared = max(p.stat().st_mtime for p in SHARED_PACKAGE.glob("*.py"))
    stale = []
    for source in model_sources():
        fmu = Path(out_dir) / f"{source.name}.fmu"
        if not fmu.is_file() or fmu.stat().st_mtime < max(newest_shared, source.path.stat().st_mtime):
            stale.append(fmu.stem)
    return stale
