"""``robofmu figures``: the simulation figures of Khelfi et al. (1996), section 5, from the shipped scenarios.

In every figure the solid line is the reduced-order observer (pole -30), dashed
the high-gain observer with theta = 30 and dotted with theta = 60, as in the paper.
"""
from __future__ import annotations

from pathlib import Path

import pandas as pd

from ..locations import shipped
from ..cosim.parallel import map_ordered
from ..cosim.plotting import overlay
from ..progress import nothing

OBSERVERS = {"roo": "reduced-order, N = -30", "hgo30": "high-gain, theta = 30",
             "hgo60": "high-gain, theta = 60"}

# number, scenario family, derived signal (name, minuend, subtrahend), joint, y label, x range, title
KHELFI_FIGURES = [
    (1, "p2p", ("e_dq[1]", "observer.dq_hat[1]", "plant.dq[1]"), "rad/s", (0, 1),
     "Angular velocity observer error, first link (point-to-point control)"),
    (2, "p2p", ("e_dq[2]", "observer.dq_hat[2]", "plant.dq[2]"), "rad/s", (0, 1),
     "Angular velocity observer error, second link (point-to-point control)"),
    (3, "p2p", ("q[1]", "plant.q[1]", None), "rad", (0, 5),
     "Response, first link, observer-based point-to-point control with gravity compensation"),
    (4, "p2p", ("q[2]", "plant.q[2]", None), "rad", (0, 5),
     "Response, second link, observer-based point-to-point control with gravity compensation"),
    (5, "traj", ("e_q[1]", "plant.q[1]", "reference.q_ref[1]"), "rad", (0, 10),
     "Tracking performance, first joint angular position (trajectory control)"),
    (6, "traj", ("e_q[2]", "plant.q[2]", "reference.q_ref[2]"), "rad", (0, 10),
     "Tracking performance, second joint angular position (trajectory control)"),
    (7, "traj", ("e_dq[1]", "plant.dq[1]", "reference.dq_ref[1]"), "rad/s", (0, 10),
     "Tracking performance, first joint angular velocity (trajectory control)"),
    (8, "traj", ("e_dq[2]", "plant.dq[2]", "reference.dq_ref[2]"), "rad/s", (0, 10),
     "Tracking performance, second joint angular velocity (trajectory control)"),
]


def _run(task: tuple[str, str | None]) -> pd.DataFrame:
    from ..api import run

    path, fmu_dir = task
    return run(path, fmu_dir=fmu_dir, build=False)


RUNS = [f"{family}_{obs}" for family in ("p2p", "traj") for obs in OBSERVERS]


def khelfi_runs(fmu_dir: Path | None = None, workers: int | None = None, progress=nothing) -> dict[str, pd.DataFrame]:
    """The six shipped Khelfi scenarios, run in parallel; keys like ``p2p_roo``;
    ``progress(label)`` as each run finishes."""
    from ..api import ensure_fmus

    paths = [str(shipped("scenarios") / f"khelfi_{n}.toml") for n in RUNS]
    fmu_dir = ensure_fmus(fmu_dir, quiet=True, scenarios=paths)
    frames = map_ordered(_run, [(path, fmu_dir and str(fmu_dir)) for path in paths],
                         workers, done=lambda task: progress(f"ran {Path(task[0]).stem}"))
    return dict(zip(RUNS, frames))


def khelfi_figures(out_dir: Path, fmu_dir: Path | None = None,
                   runs: dict[str, pd.DataFrame] | None = None, progress=nothing) -> list[Path]:
    """Figs 1-8 of Khelfi (1996) as PNGs in ``out_dir``; ``progress(label)`` after each run
    and figure."""
    runs = runs or khelfi_runs(fmu_dir, progress=progress)
    paths = []
    for number, family, (name, a, b), unit, xlim, title in KHELFI_FIGURES:
        frames = {}
        for obs, label in OBSERVERS.items():
            frame = runs[f"{family}_{obs}"]
            value = frame[a] - frame[b] if b else frame[a]
            frames[label] = pd.DataFrame({"time": frame["time"], name: value})
        paths.append(overlay(frames, [name], Path(out_dir) / f"khelfi_fig{number}.png",
                             title=f"Fig. {number}. {title}", ylabel=f"{name} ({unit})", xlim=xlim))
        progress(f"drew {paths[-1].name}")
    return paths
