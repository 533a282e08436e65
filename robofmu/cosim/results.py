"""Result CSVs in fmpy's format: quoted header, first column ``time``, then ``instance.variable``.

Files are written through :func:`robofmu.cosim.atomic.replacing` (a temporary file in the
same folder, then ``os.replace``; only over a regular file or nothing), so an interrupted or
failed write never leaves a truncated result behind; ``-`` writes to standard output.

Next to a result ``run.csv``: ``run.FAILED.csv`` holds what a failed run recorded,
``run.INTERRUPTED.csv`` what an interrupted one did (only when asked for, ``--keep-partial``);
a run that succeeds removes both, so they never describe an older run than ``run.csv``.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
from fmpy.util import read_csv, write_csv

from .atomic import STDOUT, writing
from ..errors import RobofmuError


def partial_path(path, kind: str) -> Path:
    """Where a failed (``kind`` "FAILED") or interrupted ("INTERRUPTED") run's partial result
    goes: ``run.csv`` -> ``run.FAILED.csv``."""
    path = Path("result.csv" if str(path) == STDOUT else path)
    return path.with_name(f"{path.stem}.{kind}{path.suffix or '.csv'}")


def failed_path(path) -> Path:
    """``run.csv`` -> ``run.FAILED.csv`` (see :func:`partial_path`)."""
    return partial_path(path, "FAILED")


def remove_partials(path) -> list[Path]:
    """After a run that wrote ``path``: the ``.FAILED.csv`` and ``.INTERRUPTED.csv`` of an
    earlier run of the same output, removed (regular files only); returns them."""
    removed = []
    if str(path) == STDOUT:
        return removed
    for kind in ("FAILED", "INTERRUPTED"):
        old = partial_path(path, kind)
        if old.is_file() and not old.is_symlink():
            old.unlink()
            removed.append(old)
    return removed


def write_result(frame: pd.DataFrame, path, inputs=()) -> Path:
    """Write a result DataFrame as an fmpy CSV, atomically (``-``: to standard output): numbers
    as fmpy's ``write_csv`` writes them (integers as integers, Booleans as ``True`` / ``False``),
    text quoted as CSV quotes it (fmpy records no String variables)."""
    records = frame.to_records(index=False)
    structured = np.rec.fromarrays([_quoted(records[n]) if records[n].dtype == object else records[n]
                                    for n in records.dtype.names], names=list(frame.columns))
    with writing(path, inputs=inputs) as tmp:
        write_csv(tmp, structured)
    return Path(path)


class _Quoted:
    """A text as fmpy's ``write_csv`` writes it: ``str()`` of the value, here quoted as CSV quotes
    text (a str itself would be taken for an array: write_csv joins the items of any iterable)."""

    __slots__ = ("literal",)

    def __init__(self, text):
        self.literal = '"' + str(text).replace('"', '""') + '"'

    def __str__(self) -> str:
        return self.literal


def _quoted(texts: np.ndarray) -> np.ndarray:
    return np.array([_Quoted(t) for t in texts], dtype=object)


def read_result(path) -> pd.DataFrame:
    """Read a result CSV (robofmu's, or any fmpy-format CSV) as a DataFrame: numbers with fmpy's
    reader (exact), a CSV with Boolean or text columns with pandas (``True`` / ``true`` as bool;
    pandas 3 reads doubles back exactly by default)."""
    path = Path(path)
    if not path.is_file():
        raise RobofmuError(f"{path}: result file not found")
    try:
        traj = read_csv(str(path))
        frame = None if traj.dtype.names is None else \
            pd.DataFrame({name: traj[name] for name in traj.dtype.names})
    except ValueError:                 # a literal that is not a number: Booleans or text
        try:
            frame = pd.read_csv(path, true_values=["true"], false_values=["false"])
        except (ValueError, UnicodeDecodeError) as error:
            raise RobofmuError(f"{path}: not a result CSV ({' '.join(str(error).split())})") from None
        if frame.empty:
            raise RobofmuError(f"{path}: a header and no rows") from None
    except (IndexError, UnicodeDecodeError) as error:
        with open(path, "rb") as file:
            lines = sum(1 for line in file if line.strip())
        reason = "a header and no rows" if lines == 1 else "no header" if not lines else \
            f"not a result CSV with a header and numeric rows ({error})"
        raise RobofmuError(f"{path}: {reason}") from None
    if frame is None or "time" not in frame.columns:
        raise RobofmuError(f"{path}: no 'time' column")
    return frame
