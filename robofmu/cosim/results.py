"""Result CSVs in fmpy's format: quoted header, first column ``time``, then ``instance.variable``.

Files are written atomically (a temporary file in the same folder, then
``os.replace``), so an interrupted or failed write never leaves a truncated
result behind.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
from fmpy.util import read_csv, write_csv

from .atomic import replacing
from ..errors import RobofmuError


def failed_path(path: Path) -> Path:
    """Where a failed run's partial result goes: ``run.csv`` -> ``run.FAILED.csv``."""
    path = Path(path)
    return path.with_name(f"{path.stem}.FAILED{path.suffix or '.csv'}")


def write_result(frame: pd.DataFrame, path) -> Path:
    """Write a result DataFrame as an fmpy CSV, atomically."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    records = frame.to_records(index=False)
    structured = np.rec.fromarrays([records[n] for n in records.dtype.names],
                                   names=list(frame.columns))
    with replacing(path) as tmp:
        write_csv(tmp, structured)
    return path


def read_result(path) -> pd.DataFrame:
    """Read a result CSV (robofmu's, or any fmpy-format CSV) as a DataFrame."""
    path = Path(path)
    if not path.is_file():
        raise RobofmuError(f"{path}: result file not found")
    try:
        traj = read_csv(str(path))
    except (ValueError, IndexError) as error:
        raise RobofmuError(f"{path}: not a result CSV with a header and numeric rows ({error})") from None
    if "time" not in traj.dtype.names:
        raise RobofmuError(f"{path}: no 'time' column")
    return pd.DataFrame({name: traj[name] for name in traj.dtype.names})
