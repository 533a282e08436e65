"""``robofmu build``: turn the model sources into FMI 2.0 Co-Simulation FMUs with pythonfmu.

Each FMU source is one module in ``plant/``, ``observer/`` or ``controller/``
holding one model class. pythonfmu imports an FMU's script by its module name
inside the host process, so several FMUs in one process must not share a
script name: the script is packed as ``robofmu_<folder>_<module>.py``. The
numpy-only package ``robomodels`` (the shared math and the authoring layer)
is packed into every FMU's ``resources/``.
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
    folder: str
    path: Path

    @property
    def module_name(self) -> str:
        return f"robofmu_{self.folder}_{self.path.stem}"


def model_sources(repo: Path = REPO) -> list[ModelSource]:
    """Every FMU source module, in a stable order."""
    return [ModelSource(folder, path)
            for folder in MODEL_FOLDERS
            for path in sorted((repo / folder).glob("*.py")) if not path.name.startswith("_")]


def build_fmu(source: ModelSource, out_dir: Path, shim_so: Path | None) -> Path:
    """Build one FMU into ``out_dir``; returns the FMU path (named after the model class)."""
    from pythonfmu.builder import FmuBuilder

    if str(REPO) not in sys.path:
        sys.path.insert(0, str(REPO))  # the builder imports the script, which imports robomodels
    with tempfile.TemporaryDirectory(prefix="robofmu_build_") as tmp:
        script = Path(tmp) / f"{source.module_name}.py"
        shutil.copy2(source.path, script)
        fmu = FmuBuilder.build_FMU(script, dest=out_dir, project_files=[SHARED_PACKAGE])
        sys.modules.pop(source.module_name, None)
    if shim_so is not None:
        from .fmi_shim import install_error_shim

        install_error_shim(Path(fmu), shim_so)
    return Path(fmu)


def build_all(out_dir: Path = DEFAULT_OUT, shim: bool = True) -> list[Path]:
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="robofmu_shim_") as tmp:
        shim_so = None
        if shim:
            from .fmi_shim import compile_shim

            shim_so = compile_shim(Path(tmp))
        return [build_fmu(source, out_dir, shim_so) for source in model_sources()]


def model_class_name(path: Path) -> str:
    """The FMU's name: the model class defined in a source module (read, not imported)."""
    import ast

    tree = ast.parse(path.read_text())
    classes = [node.name for node in tree.body if isinstance(node, ast.ClassDef)]
    return classes[-1]


def model_names(repo: Path = REPO) -> list[str]:
    return [model_class_name(source.path) for source in model_sources(repo)]


def stale_fmus(out_dir: Path = DEFAULT_OUT) -> list[str]:
    """Models whose FMU is missing in ``out_dir`` or older than a source it is built from."""
    newest_shared = max(p.stat().st_mtime for p in SHARED_PACKAGE.glob("*.py"))
    stale = []
    for source in model_sources():
        fmu = Path(out_dir) / f"{model_class_name(source.path)}.fmu"
        if not fmu.is_file() or fmu.stat().st_mtime < max(newest_shared, source.path.stat().st_mtime):
            stale.append(fmu.stem)
    return stale
