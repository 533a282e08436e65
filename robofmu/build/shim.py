"""Install the FMI error shim (fmi_shim.c) into pythonfmu-built FMUs.

pythonfmu 0.7.0 reports every Python exception raised in a slave method as
fmi2Fatal, needs the host to have loaded libpython, crashes C hosts at exit and
accepts any GUID.  The shim is a small C library that takes the place of the FMU's
linux64 binary, loads pythonfmu's original from next to itself and fixes these
(see the header comment of fmi_shim.c): it reports those exceptions as fmi2Error,
loads the Python recorded here when the host has none, releases pythonfmu's
interpreter state before exit and rejects a GUID other than the FMU's.
It also implements fmi2SetRealInputDerivatives and fmi2GetRealOutputDerivatives,
which pythonfmu's binary does not offer: an FMU built without the shim says so in
its model description (:func:`drop_derivative_capabilities`).

Typical use after ``FmuBuilder.build_FMU``::

    shim = compile_shim(build_dir)
    install_error_shim(fmu_path, shim)
"""

from __future__ import annotations

import re
import sys
import sysconfig
import xml.etree.ElementTree as ET
import zipfile
from pathlib import Path

from .pack import rewrite_fmu

SHIM_SOURCE = Path(__file__).with_name("fmi_shim.c")

# fmi_shim.c derives the inner library's name from its own: <stem>.so loads
# <stem>_pythonfmu.so from the same directory.  Keep the two in sync.
INNER_SUFFIX = "_pythonfmu.so"
SETTINGS_SUFFIX = "_shim.txt"     # fmi_shim.c's SETTINGS_SUFFIX
BINARY_DIR = "binaries/linux64"


def compile_shim(build_dir: Path) -> Path:
    """Compile fmi_shim.c into ``build_dir/fmi_shim.so`` and return its path.

    Raises RuntimeError if no C compiler is available or compilation fails.
    """
    from .native import compile_c

    return compile_c(SHIM_SOURCE, Path(build_dir) / "fmi_shim.so", "the FMI error shim")


def _identity(fmu: zipfile.ZipFile) -> tuple[str, str, bool]:
    """The FMU's CoSimulation model identifier, its GUID, and whether it says it can interpolate
    its inputs (robofmu's RobotFmu with inputs: a model the shim may ask for its array)."""
    try:
        root = ET.fromstring(fmu.read("modelDescription.xml"))
    except KeyError:
        raise ValueError(f"{fmu.filename}: no modelDescription.xml") from None
    cosim = root.find("CoSimulation")
    identifier = cosim.get("modelIdentifier") if cosim is not None else None
    if not identifier or not root.get("guid"):
        raise ValueError(
            f"{fmu.filename}: modelDescription.xml has no CoSimulation/@modelIdentifier or no guid"
        )
    return identifier, root.get("guid"), cosim.get("canInterpolateInputs") == "true"


def host_python() -> dict[str, str]:
    """The Python a C host loads for these FMUs, recorded at build time: this interpreter's
    shared libpython (empty if it has none) and its executable (whose sys.path, virtual
    environment included, the embedded interpreter then gets)."""
    library = ""
    if sysconfig.get_config_var("Py_ENABLE_SHARED"):
        name = sysconfig.get_config_var("INSTSONAME") or sysconfig.get_config_var("LDLIBRARY")
        candidate = Path(sysconfig.get_config_var("LIBDIR") or "") / (name or "")
        library = str(candidate) if name and candidate.is_file() else ""
    return {"libpython": library, "python": sys.executable or ""}


def shim_settings(guid: str, python: dict[str, str] | None = None, model_array: bool = False) -> bytes:
    """``binaries/linux64/<id>_shim.txt``, read by the shim when it is loaded (key=value lines);
    ``model_array``: the model hands the shim its input array (robofmu.authoring.robot_fmu,
    DERIVATIVE_BUFFER), which the shim then asks for at fmi2ExitInitializationMode."""
    python = host_python() if python is None else python
    for key, value in (("guid", guid), *python.items()):
        if "\n" in value or "\r" in value:
            raise ValueError(f"shim setting {key} cannot hold a line break: {value!r}")
    return (f"# robofmu FMI shim settings (see robofmu/build/fmi_shim.c)\n"
            f"guid={guid}\n"
            f"libpython={python['libpython']}\n"
            f"python={python['python']}\n"
            f"model_array={int(model_array)}\n").encode()


def install_error_shim(fmu_path: Path, shim_so: Path, python: dict[str, str] | None = None) -> None:
    """Put the shim in front of pythonfmu's linux64 binary inside ``fmu_path``.

    ``binaries/linux64/<id>.so`` becomes the shim, pythonfmu's original is kept as
    ``binaries/linux64/<id>_pythonfmu.so`` and ``binaries/linux64/<id>_shim.txt`` records
    the modelDescription's GUID (checked at fmi2Instantiate) and the Python a C host loads
    (``python``, default :func:`host_python`); all other members are copied unchanged.

    Raises ValueError if the FMU is already shimmed (shimming twice would
    make the shim load itself) or has no linux64 binary.
    """
    fmu_path = Path(fmu_path)
    shim_bytes = Path(shim_so).read_bytes()

    with zipfile.ZipFile(fmu_path) as source:
        identifier, guid, model_array = _identity(source)
        names = set(source.namelist())
    binary = f"{BINARY_DIR}/{identifier}.so"
    inner = f"{BINARY_DIR}/{identifier}{INNER_SUFFIX}"
    if inner in names:
        raise ValueError(f"{fmu_path}: already shimmed ({inner} present)")
    if binary not in names:
        raise ValueError(f"{fmu_path}: no {binary} to shim")
    settings = shim_settings(guid, python, model_array)

    def edit(info, data):
        if info.filename != binary:
            return [(info, data)]
        # The libraries keep the original entry's timestamp and permission bits.
        text = _renamed(info, f"{BINARY_DIR}/{identifier}{SETTINGS_SUFFIX}")
        text.external_attr = 0o644 << 16
        return [(_renamed(info, inner), data), (_renamed(info, binary), shim_bytes), (text, settings)]

    rewrite_fmu(fmu_path, edit)


def _renamed(info: zipfile.ZipInfo, name: str) -> zipfile.ZipInfo:
    new = zipfile.ZipInfo(name, date_time=info.date_time)
    new.external_attr = info.external_attr
    new.create_system = info.create_system
    new.compress_type = zipfile.ZIP_DEFLATED
    return new


def drop_derivative_capabilities(fmu_path: Path) -> None:
    """Declare ``canInterpolateInputs="false"`` and no ``maxOutputDerivativeOrder`` in an FMU
    left without the shim (``robofmu build --no-shim``): pythonfmu's binary answers both
    derivative calls with "not supported". Rewrites the FMU atomically, the text otherwise as is."""

    def edit(info, data):
        if info.filename != "modelDescription.xml":
            return [(info, data)]
        text = data.decode("utf-8").replace('canInterpolateInputs="true"', 'canInterpolateInputs="false"')
        return [(info, re.sub(r'\s+maxOutputDerivativeOrder="\d+"', "", text).encode("utf-8"))]

    rewrite_fmu(fmu_path, edit)
