"""ecos (the ``ecos`` program of the ``ecospy`` wheel) running an exported SSP, as its users would.

ecos 0.7 is a C++ co-simulation engine that reads SSP 1.0 and loads the FMUs in its own
process (no Python of its own: robofmu's shim loads the FMUs' Python, see
``robofmu/build/fmi_shim.c``). Its command line::

    ecos simulate --path SYSTEM.ssp --stepSize H --stopTime T --parameterSet NAME

``--stepSize`` is required (ecos does not read the OSP step annotation). ecos applies an
SSP's parameter bindings only as the parameter set named by ``--parameterSet`` (it reads
each binding's ``ssv:ParameterSet/@name`` as a variant and applies none unless one is
named); every set of a robofmu export carries the system's name
(:func:`robofmu.engines.ssp.system_name`), so that one name applies them all.

ecos writes its result into its working folder, named after the SSP file (``X.ssp`` gives
``X.csv``, whatever the system inside is called; measured with ecos 0.7.2): columns
``iterations``, ``time`` and ``instance::variable[TYPE]`` for every variable (``[REAL]``; a
String ``[STR]``), values with six decimals (``%f``), which bounds any comparison at about 5e-7.
:func:`run_ecos` reads Real variables only (a recorded variable of another type is an error
naming its column). The wheel's ``ecos`` binary needs Debian's ``libtbb12`` (``apt-get install
libtbb12``) and is installed without its executable bit.

ecos exchanges values like libcosim (initialisation rounds over the connections, then
Jacobi with one exchange per step); :func:`run_ecos` returns the same frame as robofmu's
master for the scenario's recorded variables.
"""
from __future__ import annotations

import os
import shutil
import stat
import subprocess
import tempfile
from pathlib import Path

import pandas as pd

from ..cosim.lifetime import scratch_dir, tied_to_us
from ..errors import RobofmuError
from ..locations import user_cache


def ecos_program() -> Path:
    """The wheel's ``ecos`` binary, runnable (copied with its executable bit into the user cache
    when the wheel installed it without). Raises RobofmuError when ecospy is not installed."""
    try:
        import ecospy
    except ImportError as error:
        raise RobofmuError(f"ecos needs the ecospy package (pip install ecospy): {error}") from None
    program = Path(ecospy.__file__).parent / "binaries" / "ecos"
    if not program.is_file():
        raise RobofmuError(f"{program}: ecospy ships no ecos program for this platform")
    if os.access(program, os.X_OK):
        return program
    runnable = user_cache() / f"ecos-{ecospy_version()}"
    if not (runnable.is_file() and runnable.stat().st_size == program.stat().st_size):
        runnable.parent.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=runnable.parent, delete=False) as tmp:
            shutil.copyfile(program, tmp.name)
            os.chmod(tmp.name, os.stat(tmp.name).st_mode | stat.S_IXUSR)
            os.replace(tmp.name, runnable)
    return runnable


def ecospy_version() -> str:
    from importlib.metadata import version

    return version("ecospy")


def run_ecos(ssp_path, scenario, parameter_set: str | None = None) -> pd.DataFrame:
    """Run ``ssp_path`` (exported from ``scenario``, which gives step, stop and what to record)
    with ``ecos simulate``; ``parameter_set`` defaults to the system's name. Raises
    RobofmuError when ecos fails (with the last line of its log)."""
    from .ssp import system_name

    program = ecos_program()
    name = parameter_set or system_name(scenario)
    with scratch_dir("ecos") as tmp:       # ecos dies with us and leaves nothing behind
        command = [str(program), "simulate", "--path", str(Path(ssp_path).resolve()),
                   "--stepSize", repr(scenario.step), "--startTime", repr(scenario.start),
                   "--stopTime", repr(scenario.stop), "--parameterSet", name]
        child = subprocess.run(command, cwd=tmp, capture_output=True, text=True,
                               env={**os.environ, "TMPDIR": str(tmp)}, preexec_fn=tied_to_us())
        result = tmp / f"{Path(ssp_path).stem}.csv"      # named after the archive, not the system
        if child.returncode != 0 or not result.is_file():
            log = (child.stdout + child.stderr).strip().splitlines() or ["no output"]
            what = f"exit status {child.returncode}" if child.returncode else f"no {result.name} written"
            raise RobofmuError(f"ecos: {Path(ssp_path).name}: {what}: {log[-1]}")
        table = pd.read_csv(result, skipinitialspace=True)
    table.columns = [c.strip() for c in table.columns]
    frame = pd.DataFrame({"time": table["time"].to_numpy()})
    for instance, variable in scenario.record:
        column = f"{instance}::{variable}[REAL]"
        if column not in table:
            raise RobofmuError(f"ecos: no column {column} in its result")
        frame[f"{instance}.{variable}"] = table[column].to_numpy(dtype=float)
    return frame.iloc[::scenario.record_every].reset_index(drop=True)
