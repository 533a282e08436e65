"""What goes into an FMU, and the record of it: the script, the modules it imports, a manifest.

An FMU built by robofmu contains, besides pythonfmu's own files:

* ``resources/<module_name>_<hash>.py``: the model source (the script pythonfmu loads), with
  its imports of :mod:`robomodels` and :mod:`robofmu.authoring` pointed at the packed copy,
  named after a hash of its packed text (:func:`script_module`);
* ``resources/<package>/``: the packed copy, a package named
  ``robofmu_<model>_<hash of the packed modules>`` holding ``robomodels/`` and ``authoring/``
  with exactly the modules of those two packages that the script imports, directly or through
  each other (the import closure, found in the modules' syntax trees, not by importing them);
* ``resources/robofmu_manifest.json`` (:data:`MANIFEST`): what was packed and the sha256 of
  every file, the shim's source hash, pythonfmu's version and the build format; its
  ``digest`` is what :func:`robofmu.build.stale_fmus` compares to decide a rebuild, and the
  FMU's GUID is made from it (:func:`fmu_guid`: same contents, same GUID); the shim checks
  the GUID a host passes to fmi2Instantiate against it.

Why a package and a script name per FMU and content: Python caches modules by name, process-wide, and
pythonfmu imports an FMU's code from the folder the host extracted it to. Under a name of its
own an FMU never picks up a copy the host process imported before: the master's own
``robomodels``, another robofmu version's, or another FMU's copy whose folder the host has
deleted since (``fmpy.simulate_fmu`` removes its extraction folder after each run), and a
changed build of the same model loaded beside the original runs its own code.
"""
from __future__ import annotations

import ast
import functools
import hashlib
import importlib.util
import json
import re
import sys
import uuid
import zipfile
from pathlib import Path

from ..cosim.atomic import replacing
from ..errors import RobofmuError
from .sources import ModelSource

FORMAT = 3                        # bump when what build_fmu writes changes (2: GUID, script name, shim settings; 3: --no-shim drops the derivative capabilities)
MANIFEST = "robofmu_manifest.json"
AUTHORING = Path(__file__).resolve().parent.parent / "authoring"


class BuildError(RobofmuError):
    """A model source that cannot be packed (one line for the CLI)."""


@functools.lru_cache(maxsize=None)
def _packed_roots() -> dict[str, tuple[str, Path]]:
    """Packed package -> (its folder name inside the packed copy, its source folder)."""
    robomodels = importlib.util.find_spec("robomodels")
    return {"robomodels": ("robomodels", Path(robomodels.submodule_search_locations[0])),
            "robofmu.authoring": ("authoring", AUTHORING)}


@functools.lru_cache(maxsize=None)
def _locate(module: str) -> tuple[str, Path] | None:
    """A packed module's path inside the packed copy and its file, or None if not packed."""
    for root, (folder, directory) in _packed_roots().items():
        if module == root or module.startswith(root + "."):
            parts = module[len(root):].lstrip(".").split(".") if module != root else []
            base = directory.joinpath(*parts)
            if base.is_dir() and (base / "__init__.py").is_file():
                return "/".join([folder, *parts, "__init__.py"]), base / "__init__.py"
            if base.with_suffix(".py").is_file():
                return "/".join([folder, *parts]) + ".py", base.with_suffix(".py")
            return None
    return None


@functools.lru_cache(maxsize=None)
def _imported_modules(text: str, module: str | None, is_package: bool, where: str) -> frozenset[str]:
    """Dotted names of the modules one file imports (absolute and relative, at any depth)."""
    found: set[str] = set()
    for node in ast.walk(ast.parse(text, filename=where)):
        if isinstance(node, ast.Import):
            for alias in node.names:
                found.add(alias.name)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                if module is None:
                    raise BuildError(f"{where}: a relative import in a model source")
                parts = module.split(".") if is_package else module.split(".")[:-1]
                base_parts = parts[:len(parts) - (node.level - 1)]
                base = ".".join(base_parts + ([node.module] if node.module else []))
            else:
                base = node.module
            found.add(base)
            found.update(f"{base}.{alias.name}" for alias in node.names)  # submodules, if they are
    return frozenset(found)


def import_closure(script: str, where: str) -> dict[str, Path]:
    """Every module of robomodels and robofmu.authoring that ``script`` needs, with the
    packages that contain them: {path inside the packed copy: source file}."""
    closure: dict[str, Path] = {}
    pending = [(None, False, script, where)]
    while pending:
        module, is_package, text, label = pending.pop()
        for name in sorted(_imported_modules(text, module, is_package, label)):
            parts = name.split(".")
            for k in range(1, len(parts) + 1):          # a module and every package above it
                located = _locate(".".join(parts[:k]))
                if located is None or located[0] in closure:
                    continue
                inner, path = located
                closure[inner] = path
                pending.append((".".join(parts[:k]), inner.endswith("__init__.py"), path.read_text(), str(path)))
    return dict(sorted(closure.items()))


def packed_package_name(source: ModelSource) -> str:
    """``robofmu_<model>_<hash>``: the name the packed copy has inside this FMU."""
    digest = hashlib.sha256()
    for inner, path in import_closure(source.script_text(), str(source.path)).items():
        digest.update(inner.encode() + b"\0" + path.read_bytes())
    return f"robofmu_{source.name.lower()}_{digest.hexdigest()[:12]}"


_IMPORT = re.compile(r"^(\s*from\s+)(robomodels|robofmu\.authoring)\b", re.MULTILINE)


def rewrite_imports(text: str, package: str, where: str) -> str:
    """Point ``from robomodels...`` / ``from robofmu.authoring...`` imports at the packed copy.

    Only the ``from X import y`` form is supported (``import robomodels.x`` would bind the
    name ``robomodels``, which does not exist inside the FMU); anything else is a BuildError.
    """
    _check_packable_imports(text, where)
    folders = {root: folder for root, (folder, _) in _packed_roots().items()}
    return _IMPORT.sub(lambda m: f"{m.group(1)}{package}.{folders[m.group(2)]}", text)


@functools.lru_cache(maxsize=None)
def _check_packable_imports(text: str, where: str) -> None:
    """Every import of robomodels / robofmu is ``from robomodels[.x] import ...`` or
    ``from robofmu.authoring[.x] import ...`` on a line of its own (what rewrite_imports rewrites)."""
    lines = text.splitlines()
    for node in ast.walk(ast.parse(text, filename=where)):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and not node.level:
            names = [node.module or ""]
        else:
            continue
        for name in names:
            root = name.split(".")[0]
            if root not in ("robomodels", "robofmu"):
                continue
            if (not isinstance(node, ast.ImportFrom) or not _IMPORT.match(lines[node.lineno - 1])
                    or (root == "robofmu" and not (name + ".").startswith("robofmu.authoring."))):
                raise BuildError(f"{where}: line {node.lineno}: import {name} cannot be packed "
                                 "(write `from robomodels... import name` or "
                                 "`from robofmu.authoring... import name`)")


def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _pythonfmu_version() -> str:
    from pythonfmu import __version__

    return __version__


def script_module(source: ModelSource, script: str) -> str:
    """The script's module name inside the FMU: the source's name and a hash of the packed
    script (which names the packed package, itself hashed over the packed modules). pythonfmu
    imports the script by this name into the host's interpreter, where a module is cached by
    name: a changed build of the same model, loaded beside the original, must not find the
    original's module there."""
    return f"{source.module_name}_{_sha256(script.encode())[:12]}"


def fmu_guid(digest: str) -> str:
    """The FMU's GUID: the first 128 bits of its manifest digest as a UUID (same contents,
    same GUID; the version bits say 5, name-based)."""
    return "{" + str(uuid.UUID(hex=digest[:32], version=5)) + "}"


def packed_files(source: ModelSource) -> tuple[str, str, dict[str, str]]:
    """(package name, script text, {path inside resources/: text}) as they go into the FMU."""
    package = packed_package_name(source)
    script = rewrite_imports(source.script_text(), package, str(source.path))
    files = {f"{package}/__init__.py": f'"""robofmu\'s model code packed into the FMU {source.name}."""\n'}
    for inner, path in import_closure(source.script_text(), str(source.path)).items():
        files[f"{package}/{inner}"] = rewrite_imports(path.read_text(), package, str(path))
    return package, script, files


def manifest(source: ModelSource, shim_source: Path | None) -> dict:
    """The manifest an FMU built now from ``source`` gets (see the module docstring)."""
    from .. import __version__

    package, script, files = packed_files(source)
    content = {
        "format": FORMAT,
        "model": source.name,
        "source": f"{source.folder}/{source.path.name}",
        "variant": dict(source.attributes) if source.is_subclass else None,
        "script": {"file": f"{script_module(source, script)}.py", "sha256": _sha256(script.encode())},
        "package": package,
        "packed": {name: _sha256(text.encode()) for name, text in files.items()},
        "shim": None if shim_source is None else {"source": shim_source.name,
                                                  "sha256": _sha256(shim_source.read_bytes())},
        "pythonfmu": _pythonfmu_version(),
    }
    digest = _sha256(json.dumps(content, sort_keys=True).encode())
    return {**content, "digest": digest, "guid": fmu_guid(digest), "robofmu": __version__}


def rewrite_fmu(fmu_path: Path, edit) -> None:
    """Rewrite the FMU's zip atomically (new zip next to it, then os.replace), so a failure
    leaves the original intact. ``edit(info, data)`` returns the [(ZipInfo, bytes)] that
    replace one member (``[(info, data)]`` keeps it)."""
    fmu_path = Path(fmu_path)
    with zipfile.ZipFile(fmu_path) as source, \
            replacing(fmu_path, keep_mode_of=fmu_path) as tmp_name, \
            zipfile.ZipFile(tmp_name, "w", zipfile.ZIP_DEFLATED) as target:
        target.comment = source.comment
        for info in source.infolist():
            for new_info, data in edit(info, source.read(info)):
                target.writestr(new_info, data)


def set_guid(fmu: Path, guid: str) -> None:
    """Give the built FMU's modelDescription.xml the GUID ``guid`` (pythonfmu writes a new
    random one on every build)."""
    pattern = re.compile(rb'(<fmiModelDescription\b[^>]*?\sguid=")[^"]*(")')

    def edit(info, data):
        if info.filename != "modelDescription.xml":
            return [(info, data)]
        replaced, count = pattern.subn(lambda m: m.group(1) + guid.encode() + m.group(2), data, count=1)
        if count != 1:
            raise BuildError(f"{fmu}: modelDescription.xml has no guid attribute to set")
        return [(info, replaced)]

    rewrite_fmu(fmu, edit)


def read_manifest(fmu: Path) -> dict | None:
    """The manifest of a built FMU, or None (not a robofmu FMU, unreadable, older format)."""
    try:
        with zipfile.ZipFile(fmu) as archive:
            return json.loads(archive.read(f"resources/{MANIFEST}"))
    except (OSError, KeyError, ValueError, zipfile.BadZipFile):
        return None


def content_hash(fmu: Path) -> str:
    """What an FMU computes, as a hash: its manifest's digest when robofmu built it (the same
    sources give the same digest on every machine and build), else the sha256 of the file."""
    built = read_manifest(fmu)
    if built is not None and built.get("digest"):
        return f"manifest:{built['digest']}"
    return f"sha256:{_sha256(Path(fmu).read_bytes())}"


def build_fmu(source: ModelSource, out_dir: Path, shim_so: Path | None,
              shim_source: Path | None = None) -> Path:
    """Build one FMU into ``out_dir``; returns its path (named after the model).

    ``shim_so`` is the compiled error shim (None: pythonfmu's binary as is) and
    ``shim_source`` its C source, recorded in the manifest.
    """
    from pythonfmu.builder import FmuBuilder

    record = manifest(source, shim_source if shim_so is not None else None)
    package, script_text, files = packed_files(source)
    from ..cosim.lifetime import scratch_dir

    with scratch_dir("build") as tmp:
        for name, text in files.items():
            target = Path(tmp) / name
            target.parent.mkdir(parents=True, exist_ok=True)
            target.write_text(text)
        script = Path(tmp) / record["script"]["file"]
        script.write_text(script_text)
        (Path(tmp) / MANIFEST).write_text(json.dumps(record, indent=2, sort_keys=True) + "\n")
        # The builder imports the script (to read its variables) with the script's folder on
        # sys.path, where the packed copy sits too.
        fmu = FmuBuilder.build_FMU(script, dest=out_dir, project_files=[Path(tmp) / package, Path(tmp) / MANIFEST])
        for name in [m for m in sys.modules if m == script.stem or m.startswith(package)]:
            sys.modules.pop(name)
        if str(Path(tmp)) in sys.path:
            sys.path.remove(str(Path(tmp)))
    set_guid(Path(fmu), record["guid"])
    from .shim import drop_derivative_capabilities, install_error_shim

    if shim_so is not None:
        install_error_shim(Path(fmu), shim_so)
    else:
        drop_derivative_capabilities(Path(fmu))
    return Path(fmu)

