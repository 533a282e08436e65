"""The simulation figures of Humaloja et al. (VDC with decentralized observers), section 7.

From runs of the shipped scenarios ``humaloja_vdc2`` (the paper's 2-link case, Theorem
6.3's initial state q_hat(0) = q_d(0)), ``humaloja_vdc2_authors`` (the same started as the
authors' Simulink model was: every observer state 0) and ``humaloja_vdc4`` (the same design
on 4 links), recorded at every communication point:

* Fig. 2: joint angles q_i and the desired q_d,i;
* Fig. 3: tracking errors e_i = q_i - q_d,i, with the detail for t >= 1 s in red axes;
* Fig. 4: observed velocities minus the desired ones. The authors' plot script
  (lassipau/VDC-observer-simulation, ``simplotsrev1.m``) draws ``q1dothat - qdd1`` and
  ``q2dothat - qdd2``, where their model takes q1dothat from the link-1 observer (omega_hat_1)
  and q2dothat = omega_hat_2 - omega_hat_1 from the link-2 observer: the solid lines are these
  link-observer joint rates (omega_hat_i - omega_hat_{i-1}) - qdot_d,i; the dashed lines the
  joint observers' qdot_hat_i - qdot_d,i. Detail for t >= 1 s in red axes; for
  ``humaloja_vdc2_authors`` the axes limits of that script ([-2, 0.1] rad/s, detail
  +-1.5e-2 rad/s; Fig. 3 detail +-5e-3 rad);
* the Lyapunov function v of (42) along both runs (log scale), which the paper only uses
  in the proof of Theorem 6.3.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from ..cosim.parallel import map_ordered
from ..locations import shipped
from ..progress import nothing

SCENARIOS = {"humaloja": "humaloja_vdc2.toml", "humaloja_authors": "humaloja_vdc2_authors.toml",
             "humaloja4": "humaloja_vdc4.toml"}
# the authors' plot script's limits (simplotsrev1.m): (main axes, detail axes) per figure
AUTHORS_LIMITS = {3: ((-0.01, 0.21), (-5e-3, 5e-3)), 4: ((-2.0, 0.1), (-1.5e-2, 1.5e-2))}
DETAIL_FROM = 1.0   # s, the red detail axes of Figs 3 and 4


def _run(task: tuple[str, str | None]) -> pd.DataFrame:
    from ..api import run

    path, fmu_dir = task
    return run(path, fmu_dir=fmu_dir, every=1, build=False)


def vdc_runs(fmu_dir: Path | None = None, progress=nothing) -> dict[str, pd.DataFrame]:
    """Both shipped VDC scenarios, run in parallel, every communication point recorded;
    ``progress(label)`` as each run finishes."""
    from ..api import ensure_fmus

    names = list(SCENARIOS)
    paths = [str(shipped("scenarios") / SCENARIOS[n]) for n in names]
    fmu_dir = ensure_fmus(fmu_dir, quiet=True, scenarios=paths)
    frames = map_ordered(_run, [(path, fmu_dir and str(fmu_dir)) for path in paths],
                         done=lambda task: progress(f"ran {Path(task[0]).stem}"))
    return dict(zip(names, frames))


# the files vdc_figures draws
FIGURES = [f"{key}_fig{n}.png" for key in SCENARIOS for n in (2, 3, 4)] + ["humaloja_lyapunov.png"]


def joints(frame: pd.DataFrame) -> int:
    return sum(1 for c in frame.columns if c.startswith("plant.q["))


def _signal(frame, base, n):
    return np.stack([frame[f"{base}[{i}]"].to_numpy() for i in range(1, n + 1)], axis=1)


def lyapunov_of(frame: pd.DataFrame, scenario) -> np.ndarray:
    """v of (42) along a recorded run of ``scenario``: the link and joint inertias of the plant's
    robot model (M_B of (47), I_m) and the observer's gains ell, asked of the models."""
    from robomodels import vdc

    from .models import study_models, with_role

    models = study_models(scenario)
    chain = with_role(scenario, "plant", models).study.chain
    ell = with_role(scenario, "observer", models).study.ell
    n = joints(frame)

    def link(prefix):
        return np.stack([_signal(frame, f"{prefix}_{c}", n) for c in ("x", "y", "omega")], axis=2)

    return vdc.lyapunov(chain, ell, link("controller.V_r"), link("plant.V"),
                        link("observer.V_hat"), _signal(frame, "controller.dq_r", n),
                        _signal(frame, "plant.dq", n), _signal(frame, "observer.dq_hat", n),
                        _signal(frame, "observer.q_hat", n), _signal(frame, "plant.q", n))


def region_of(frame: pd.DataFrame, scenario) -> tuple[float, float]:
    """(||x(0)||, the radius of (41)) for a recorded run of ``scenario``: x(0) from its first
    row, the radius from the models' gains and the reference's bound, asked of the controller's
    study object (``region_41``, robomodels.vdc_study, the one ``robofmu run`` warns with)."""
    from .models import by_role, study_models

    roles = by_role(study_models(scenario))
    first = frame.iloc[0]
    start = {}
    for role, m in roles.items():
        n = joints(frame)
        prefix = f"{m.instance}."
        bases = {c[len(prefix):].split("[")[0] for c in frame.columns if c.startswith(prefix)}
        start[role] = {b: np.array([first[f"{prefix}{b}[{i}]"] for i in range(1, n + 1)]) for b in bases}
    region = roles["controller"].study.region_41(start, {role: m.study for role, m in roles.items()})
    if region is None:
        raise ValueError(f"{scenario.label}: not a VDC loop: no region (41)")
    return region


def link_joint_rates(frame: pd.DataFrame, n: int) -> np.ndarray:
    """The joint rates the link observers imply: omega_hat_i - omega_hat_{i-1} (omega_hat_0 = 0),
    what the authors' Fig. 4 plots (module docstring)."""
    omega = _signal(frame, "observer.V_hat_omega", n)
    return np.diff(omega, axis=1, prepend=0.0)


def _detail(ax, t, curves, styles, ylim=None):
    """Red inset axes with the curves for t >= DETAIL_FROM (Figs 3 and 4 of the paper)."""
    inset = ax.inset_axes([0.35, 0.45, 0.6, 0.45])
    if ylim is not None:
        inset.set_ylim(*ylim)
    mask = t >= DETAIL_FROM
    for y, (label, style) in zip(curves, styles):
        inset.plot(t[mask], y[mask], style, lw=0.9, label=label)
    inset.set_xlim(DETAIL_FROM, t[-1])
    for spine in inset.spines.values():
        spine.set_color("red")
    inset.tick_params(colors="red", labelsize=7)
    inset.yaxis.get_offset_text().set_color("red")
    inset.ticklabel_format(axis="y", style="sci", scilimits=(-2, 2))
    inset.set_title(f"t >= {DETAIL_FROM:g} s", color="red", fontsize=8)


STYLES = ["C0-", "C1-", "C2-", "C3-", "C4-", "C5-"]


def vdc_figures(out_dir: Path, fmu_dir: Path | None = None,
                runs: dict[str, pd.DataFrame] | None = None, progress=nothing) -> list[Path]:
    """Figs 2-4 of Humaloja et al. for the 2-link (``humaloja_fig*.png``), the authors' start
    (``humaloja_authors_fig*.png``) and 4-link (``humaloja4_fig*.png``) scenarios, and
    ``humaloja_lyapunov.png``; returns the paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ..api import ensure_fmus
    from ..cosim.scenario import load_scenario

    from ..cosim.plotting import TIME_LABEL, save_figure

    runs = runs or vdc_runs(fmu_dir, progress)
    out_dir = Path(out_dir)
    paths = []

    def save(fig, name):
        fig.tight_layout()
        paths.append(save_figure(fig, out_dir / name))
        progress(f"drew {name}")

    for key, frame in runs.items():
        n = joints(frame)
        t = frame["time"].to_numpy()
        q, q_d = _signal(frame, "plant.q", n), _signal(frame, "reference.q_ref", n)
        dq_d = _signal(frame, "reference.dq_ref", n)
        dq_hat = _signal(frame, "observer.dq_hat", n)
        dq_link = link_joint_rates(frame, n)
        where = f"{n} links" + (", the authors' start" if key == "humaloja_authors" else "")
        limits = AUTHORS_LIMITS if key == "humaloja_authors" else {}
        main = {figure: ylim[0] for figure, ylim in limits.items()}
        detail = {figure: ylim[1] for figure, ylim in limits.items()}

        fig, ax = plt.subplots(figsize=(7, 4))
        for i in range(n):
            ax.plot(t, q[:, i], STYLES[i], lw=1.2, label=f"q_{i + 1}")
            ax.plot(t, q_d[:, i], STYLES[i][:2] + "--", lw=1.0, label=f"q_{i + 1}d")
        ax.set(xlabel=TIME_LABEL, ylabel="q, q_d (rad)", xlim=(t[0], t[-1]),
               title=f"Fig. 2. Joint angle trajectories and their desired values ({where})")
        ax.legend(fontsize=8, ncol=2)
        ax.grid(alpha=0.3)
        save(fig, f"{key}_fig2.png")

        e = q - q_d
        fig, ax = plt.subplots(figsize=(7, 4))
        for i in range(n):
            ax.plot(t, e[:, i], STYLES[i], lw=1.2, label=f"e_{i + 1} = q_{i + 1} - q_{i + 1}d")
        _detail(ax, t, [e[:, i] for i in range(n)], [(f"e_{i + 1}", STYLES[i]) for i in range(n)], detail.get(3))
        ax.set(xlabel=TIME_LABEL, ylabel="e = q - q_d (rad)", xlim=(t[0], t[-1]),
               title=f"Fig. 3. Tracking errors ({where})")
        if 3 in main:
            ax.set_ylim(*main[3])
        ax.legend(fontsize=8, loc="lower left")
        ax.grid(alpha=0.3)
        save(fig, f"{key}_fig3.png")

        fig, ax = plt.subplots(figsize=(7, 4))
        curves, styles = [], []
        for i in range(n):
            ax.plot(t, dq_link[:, i] - dq_d[:, i], STYLES[i], lw=1.2,
                    label=f"link observers: omega_hat_{i + 1}" + (f" - omega_hat_{i}" if i else "") + f" - dq_{i + 1}d")
            ax.plot(t, dq_hat[:, i] - dq_d[:, i], STYLES[i][:2] + "--", lw=1.0,
                    label=f"joint observer: dq_hat_{i + 1} - dq_{i + 1}d")
            curves += [dq_link[:, i] - dq_d[:, i], dq_hat[:, i] - dq_d[:, i]]
            styles += [(None, STYLES[i]), (None, STYLES[i][:2] + "--")]
        _detail(ax, t, curves, styles, detail.get(4))
        ax.set(xlabel=TIME_LABEL, ylabel="velocity error (rad/s)", xlim=(t[0], t[-1]),
               title=f"Fig. 4. Observed minus desired joint velocities ({where})")
        if 4 in main:
            ax.set_ylim(*main[4])
        ax.legend(fontsize=7, loc="lower left")
        ax.grid(alpha=0.3)
        save(fig, f"{key}_fig4.png")

    fig, ax = plt.subplots(figsize=(7, 4))
    for key, frame in runs.items():
        path = shipped("scenarios") / SCENARIOS[key]
        scenario = load_scenario(path, ensure_fmus(fmu_dir, quiet=True, scenarios=[path]))
        x0, radius = region_of(frame, scenario)
        ax.semilogy(frame["time"], lyapunov_of(frame, scenario), lw=1.2,
                    label=f"{SCENARIOS[key].removesuffix('.toml')}: ||x(0)|| = {x0:.3g}, region (41) {radius:.2g}")
    ax.set(xlabel=TIME_LABEL, ylabel="v of (42)", title="Lyapunov function v of (42) along the runs")
    ax.legend()
    ax.grid(alpha=0.3, which="both")
    save(fig, "humaloja_lyapunov.png")
    return paths
