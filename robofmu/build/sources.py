"""The FMU sources: which FMUs ``robofmu build`` makes, from which modules, in which variants.

Each FMU source is one module in ``plant/``, ``observer/`` or ``controller/`` (the shipped
folders, :func:`robofmu.locations.shipped`) holding one model class. A module whose model is
sized when built (e.g. the number of links n) declares
``FMU_VARIANTS = {"VDCRobot2": {"n_joints": 2}, ...}`` at module level; each variant is built
as a subclass of the module's model class with those class attributes, named after the variant.
Modules are read, never imported, to find this out.
"""
from __future__ import annotations

import ast
import functools
from dataclasses import dataclass
from pathlib import Path

from ..locations import MODEL_FOLDERS, shipped


@dataclass(frozen=True)
class ModelSource:
    """One FMU to build: a source module, and optionally a variant of its model class."""

    folder: str
    path: Path
    variant: str | None = None
    attributes: tuple[tuple[str, object], ...] = ()

    @property
    def name(self) -> str:
        """The FMU's name (its model identifier): the variant, or the module's model class."""
        return self.variant or model_class_name(self.path)

    @property
    def module_name(self) -> str:
        """The script's module name inside the FMU. pythonfmu imports an FMU's script by this
        name in the host process, so several FMUs in one process must not share it."""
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


def variants(path: Path) -> dict[str, dict]:
    """The module's ``FMU_VARIANTS`` (read from its AST), or {}."""
    for node in ast.parse(path.read_text()).body:
        if (isinstance(node, ast.Assign) and len(node.targets) == 1
                and getattr(node.targets[0], "id", None) == "FMU_VARIANTS"):
            return ast.literal_eval(node.value)
    return {}


def model_class_name(path: Path) -> str:
    """The FMU's name: the (last) model class defined in a source module."""
    return _last_class(Path(path).read_text())


@functools.lru_cache(maxsize=None)
def _last_class(text: str) -> str:
    classes = [node.name for node in ast.parse(text).body if isinstance(node, ast.ClassDef)]
    return classes[-1]


def folder_sources(folder: str, directory: Path) -> list[ModelSource]:
    """The FMUs of the modules in one folder (files starting with ``_`` are not models)."""
    sources = []
    for path in sorted(Path(directory).glob("*.py")):
        if path.name.startswith("_"):
            continue
        found = variants(path)
        if not found:
            sources.append(ModelSource(folder, path))
        for variant, attributes in found.items():
            sources.append(ModelSource(folder, path, variant, tuple(sorted(attributes.items()))))
    return sources


def model_sources() -> list[ModelSource]:
    """Every shipped FMU, in a stable order."""
    return [source for folder in MODEL_FOLDERS for source in folder_sources(folder, shipped(folder))]


def model_names() -> list[str]:
    return [source.name for source in model_sources()]
