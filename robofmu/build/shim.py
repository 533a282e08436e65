"""Install the FMI error shim (fmi_shim.c) into pythonfmu-built FMUs.

pythonfmu 0.7.0 reports every Python exception raised in a slave method as
fmi2Fatal.  The shim is a small C library that takes the place of the FMU's
linux64 binary, loads pythonfmu's original from next to itself and reports
those exceptions as fmi2Error instead (see the header comment of fmi_shim.c).

Typical use after ``FmuBuilder.build_FMU``::

    shim = compile_shim(build_dir)
    install_error_shim(fmu_path, shim)
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
import zipfile
from pathlib import Path

from ..cosim.atomic import replacing

SHIM_SOURCE = Path(__file__).with_name("fmi_shim.c")

# fmi_shim.c derives the inner library's name from its own: <stem>.so loads
# <stem>_pythonfmu.so from the same directory.  Keep the two in sync.
INNER_SUFFIX = "_pythonfmu.so"
BINARY_DIR = "binaries/linux64"


def compile_shim(build_dir: Path) -> Path:
    """Compile fmi_shim.c into ``build_dir/fmi_shim.so`` and return its path.

    Raises RuntimeError if no C compiler is available or compilation fails.
    """
    from .native import compile_c

    return compile_c(SHIM_SOURCE, Path(build_dir) / "fmi_shim.so", "the FMI error shim")


def _model_identifier(fmu: zipfile.ZipFile) -> str:
    try:
        root = ET.fromstring(fmu.read("modelDescription.xml"))
    except KeyError:
        raise ValueError(f"{fmu.filename}: no modelDescription.xml") from None
    cosim = root.find("CoSimulation")
    identifier = cosim.get("modelIdentifier") if cosim is not None else None
    if not identifier:
        raise ValueError(
            f"{fmu.filename}: modelDescription.xml has no CoSimulation/@modelIdentifier"
        )
    return identifier


def install_error_shim(fmu_path: Path, shim_so: Path) -> None:
    """Put the shim in front of pythonfmu's linux64 binary inside ``fmu_path``.

    ``binaries/linux64/<id>.so`` becomes the shim and pythonfmu's original is
    kept as ``binaries/linux64/<id>_pythonfmu.so``; all other members are
    copied unchanged.  The FMU is rewritten atomically (new zip next to it,
    then os.replace), so a failure leaves the original intact.

    Raises ValueError if the FMU is already shimmed (shimming twice would
    make the shim load itself) or has no linux64 binary.
    """
    fmu_path = Path(fmu_path)
    shim_bytes = Path(shim_so).read_bytes()

    with zipfile.ZipFile(fmu_path) as source:
        identifier = _model_identifier(source)
        binary = f"{BINARY_DIR}/{identifier}.so"
        inner = f"{BINARY_DIR}/{identifier}{INNER_SUFFIX}"
        names = set(source.namelist())
        if inner in names:
            raise ValueError(f"{fmu_path}: already shimmed ({inner} present)")
        if binary not in names:
            raise ValueError(f"{fmu_path}: no {binary} to shim")

        # the FMU keeps its own mode
        with replacing(fmu_path, keep_mode_of=fmu_path) as tmp_name, \
                zipfile.ZipFile(tmp_name, "w", zipfile.ZIP_DEFLATED) as target:
            target.comment = source.comment
            for info in source.infolist():
                data = source.read(info)
                if info.filename != binary:
                    target.writestr(info, data)
                    continue
                # Both libraries keep the original entry's timestamp and
                # permission bits; only names and contents move.
                target.writestr(_renamed(info, inner), data)
                target.writestr(_renamed(info, binary), shim_bytes)


def _renamed(info: zipfile.ZipInfo, name: str) -> zipfile.ZipInfo:
    new = zipfile.ZipInfo(name, date_time=info.date_time)
    new.external_attr = info.external_attr
    new.create_system = info.create_system
    new.compress_type = zipfile.ZIP_DEFLATED
    return new
