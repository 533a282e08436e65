"""``robofmu report DIR``: figures and a Markdown report of a sweep's ``metrics.csv``.

Writes ``DIR/report.md`` and ``DIR/figures/*.png``:

* ``error_vs_time.png``: ||q_hat' - q'|| over time for several H per observer and
  integrator (needs the run CSVs in ``DIR/runs``; skipped with a note otherwise);
* ``rate_vs_H.png``: fitted convergence rate (joint 1) against H, with the
  continuous-time rate and the rate the same fit gives on the sampled linear observer
  error dynamics (:mod:`robofmu.study.theory`);
* ``floor_vs_H.png``: error floor against H on log-log axes, measured and predicted
  (quasi-steady hold bias), with the fitted order per observer, integrator, ordering and
  hold (one row of panels per integrator; colour: the hold, line: the ordering);
* ``stability.png``: spectral radius of the sampled linearized closed loop against H,
  with the measured runs marked stable / diverged;
* ``claim_vs_H.png`` (when the sweep has a reduced-order and a high-gain observer): the
  ratio of their velocity-error integrals against H per hold, with the paper's claim
  (Khelfi et al.: about half for the same pole, about equal for twice the pole) marked.

* ``rates_vs_Hc.png`` (multi-rate sweeps, ``--vary <instance>.step=...``): the error floor and
  the spectral radius of the lifted sampled loop against the slowest FMU's step H_c, one line
  per rate configuration (e.g. the observer at H_c and at H_c / 10), with the measured and
  predicted stability boundaries in H_c.

Rows are grouped by observer, integrator, ordering and hold (a metrics.csv from before the
holds counts as zero-order). Every number in the report comes from metrics.csv; the
comparisons with theory ("agrees" / "disagrees") use the thresholds stated in the report.
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pandas as pd

from ..cosim.plotting import TIME_LABEL
from ..errors import RobofmuError

REQUIRED_COLUMNS = ("scenario", "observer", "integrator", "ordering", "step", "stop", "status", "diverged")
FIGURES = ("error_vs_time.png", "rate_vs_H.png", "floor_vs_H.png", "stability.png", "claim_vs_H.png",
           "rates_vs_Hc.png")
FLOOR_FIT_MAX_STEP = 1e-2      # the asymptotic range for the fitted orders
FLOOR_RATIO_TOL = 0.3          # |measured/predicted - 1| within which the floor "agrees"
ORDER_TOL = 0.25
HOLD_COLORS = {"zero-order": "C0", "extrapolate": "C1", "interpolate": "C2", "output-derivatives": "C3",
               "extrapolate-2": "C4", "per-connection": "C5"}
ORDERING_LINES = {"jacobi": ("--", "o"), "gauss-seidel": ("-", "s")}
CLAIM = {1: 0.5, 2: 1.0}       # Khelfi et al.: roo / hgo about half (same pole), about equal (twice the pole)


def _style(integrator: str, ordering: str, hold: str) -> tuple[str, str, str]:
    """(colour, line style, marker): colour by hold, line and marker by ordering; Euler hollow."""
    line, marker = ORDERING_LINES.get(ordering, (":", "x"))
    return HOLD_COLORS.get(hold, "k"), line, marker


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _groups(m: pd.DataFrame):
    """Each observer's rows, observers in the order the sweep first ran them (its scenarios' order)."""
    for observer in m["observer"].dropna().unique():
        yield observer, m[m["observer"] == observer]


def _lines(frame: pd.DataFrame):
    for (integrator, ordering, hold), part in frame.groupby(["integrator", "ordering", "hold"], sort=False):
        yield integrator, ordering, hold, part.sort_values("step")


def _integrators(m: pd.DataFrame) -> list[str]:
    return sorted(m["integrator"].dropna().unique(), key=lambda s: s != "rk4")


def summary(m: pd.DataFrame) -> pd.DataFrame:
    """One row per observer, integrator, ordering and hold: stability, floor order and agreement."""
    from .metrics import fitted_order, largest_stable_step

    rows = []
    for observer, frame in _groups(m):
        for integrator, ordering, hold, part in _lines(frame):
            steps = part["step"].to_numpy(float)
            diverged = part["diverged"].astype(bool).to_numpy()
            stable = largest_stable_step(steps, diverged)
            above = steps[diverged & (steps > (stable if math.isfinite(stable) else 0))]
            first_diverged = float(above.min()) if len(above) else math.nan
            fit = part[(part["step"] <= FLOOR_FIT_MAX_STEP) & ~part["diverged"].astype(bool)
                       & (part["status"] == "ok")]
            ratio = (fit["floor"] / fit["theory_floor"]).replace([np.inf, -np.inf], np.nan)
            small = part[part["status"] == "ok"].head(1)
            rows.append({
                "observer": observer, "integrator": integrator, "ordering": ordering, "hold": hold,
                "largest_stable_step": stable, "first_diverged_step": first_diverged,
                "predicted_boundary": _first(part["theory_boundary"]),
                "euler_limit": _first(part["theory_euler_limit"]),
                "floor_order": fitted_order(fit["step"], fit["floor"]),
                "predicted_floor_order": fitted_order(fit["step"], fit["theory_floor"]),
                "floor_ratio_median": float(ratio.median()) if ratio.notna().any() else math.nan,
                "floor_ratio_min": float(ratio.min()) if ratio.notna().any() else math.nan,
                "floor_ratio_max": float(ratio.max()) if ratio.notna().any() else math.nan,
                "smallest_step": float(small["step"].iloc[0]) if len(small) else math.nan,
                "rate_1_smallest_step": float(small["rate_1"].iloc[0]) if len(small) else math.nan,
                "predicted_fitted_rate": float(small["theory_fitted_rate"].iloc[0]) if len(small) else math.nan,
                "continuous_rate": abs(float(part["pole"].iloc[0])) if "pole" in part else math.nan,
            })
    return pd.DataFrame(rows)


def _first(series: pd.Series) -> float:
    values = series.dropna()
    return float(values.iloc[0]) if len(values) else math.nan


# --------------------------------------------------------------------- figures
def _panels(m: pd.DataFrame, height: float = 3.8):
    """One axis per observer (columns) and integrator (rows): (figure, axes, [(observer, its
    rows)], integrators)."""
    plt = _plt()
    observers, integrators = list(_groups(m)), _integrators(m)
    fig, axes = plt.subplots(len(integrators), len(observers), figsize=(5.0 * len(observers), height * len(integrators)),
                             squeeze=False)
    return fig, axes, observers, integrators


def _cells(m: pd.DataFrame, axes, observers, integrators):
    """(axis, observer, integrator, that observer's rows with that integrator) for every panel."""
    for r, integrator in enumerate(integrators):
        for c, (observer, frame) in enumerate(observers):
            yield axes[r, c], observer, integrator, frame[frame["integrator"] == integrator]


def _label(ax, title: str, ylabel: str, legend: int | None = 7, grid: str = "major") -> None:
    """Title, the H axis, ``ylabel``, a grid and (font size ``legend``, None: none) a legend."""
    ax.set_title(title, fontsize=9)
    ax.set_xlabel("communication step H (s)")
    ax.set_ylabel(ylabel)
    ax.grid(True, which=grid, alpha=0.3)
    if legend:
        ax.legend(fontsize=legend)


def _save(fig, path: Path) -> Path:
    from ..cosim.plotting import save_figure

    return save_figure(fig, path, dpi=110)


def figure_error_vs_time(m: pd.DataFrame, root: Path, out: Path, per_axis: int = 4) -> Path | None:
    from ..cosim.results import read_result
    from .metrics import signal_columns

    plt = _plt()
    observers = list(_groups(m))
    integrators = sorted(m["integrator"].dropna().unique(), key=lambda s: s != "rk4")
    if not observers or not integrators:
        return None
    fig, axes = plt.subplots(len(observers), len(integrators), figsize=(5.2 * len(integrators), 3.0 * len(observers)),
                             squeeze=False, sharex=True)
    drew = False
    for r, (observer, frame) in enumerate(observers):
        for c, integrator in enumerate(integrators):
            ax = axes[r, c]
            first_hold = frame["hold"].iloc[0]      # the sweep's first hold (zero-order when swept)
            part = frame[(frame["integrator"] == integrator) & (frame["ordering"] == "gauss-seidel")
                         & (frame["hold"] == first_hold) & (frame["status"] == "ok")].sort_values("step")
            if not len(part):
                part = frame[(frame["integrator"] == integrator) & (frame["status"] == "ok")].sort_values("step")
            picks = part.iloc[np.unique(np.linspace(0, len(part) - 1, min(per_axis, len(part))).round().astype(int))] \
                if len(part) else part
            for k, (_, row) in enumerate(picks.iterrows()):
                path = root / str(row["run_csv"])
                if not path.is_file():
                    continue
                f = read_result(path)
                signals = signal_columns(f)   # the velocity estimate and the true velocity, by name
                if not signals["dq_hat"] or len(signals["dq_hat"]) != len(signals["dq"]):
                    continue
                e = np.linalg.norm(f[signals["dq_hat"]].to_numpy() - f[signals["dq"]].to_numpy(), axis=1)
                ax.semilogy(f["time"], np.maximum(e, 1e-12), lw=1.0, label=f"H = {row['step']:.2g} s ({row['ordering']})")
                drew = True
            ax.set_title(f"{observer}, {integrator}, {first_hold}", fontsize=9)
            ax.set_ylim(1e-7, 10)
            ax.grid(True, alpha=0.3)
            ax.legend(fontsize=7)
            if c == 0:
                ax.set_ylabel("||dq_hat - dq|| (rad/s)")
    for ax in axes[-1]:
        ax.set_xlabel(TIME_LABEL)
    fig.tight_layout()
    if not drew:
        plt.close(fig)
        return None
    return _save(fig, out / "error_vs_time.png")


def figure_rate(m: pd.DataFrame, out: Path) -> Path:
    fig, axes, observers, integrators = _panels(m)
    for ax, observer, integrator, frame in _cells(m, axes, observers, integrators):
        for _, ordering, hold, part in _lines(frame):
            color, _, marker = _style(integrator, ordering, hold)
            ok = part[part["status"] == "ok"]
            ax.plot(ok["step"], ok["rate_1"], marker, color=color, ms=4, ls="none", mfc="none",
                    label=f"measured {ordering}, {hold}")
        part = frame.drop_duplicates("step").sort_values("step")
        if len(part):
            ax.plot(part["step"], part["theory_fitted_rate"], "-", color="k", lw=1,
                    label="theory: fit of the sampled linear error")
        pole = abs(float(frame["pole"].iloc[0])) if len(frame) else math.nan
        if math.isfinite(pole):  # an observer without one design pole has no reference rate
            ax.axhline(pole, color="gray", lw=1, ls=":", label=f"continuous-time rate {pole:g}/s")
            ax.set_ylim(0, 3 * pole)
        limit = frame["theory_euler_limit"].dropna()
        if len(limit):
            ax.axvline(float(limit.iloc[0]), color="C3", lw=0.8, ls=":", label="Euler limit 2/|pole|")
        ax.set_xscale("log")
        _label(ax, f"{observer}, {integrator}", "fitted rate, joint 1 (1/s)", legend=None)
    axes[0, 0].legend(fontsize=6)
    fig.tight_layout()
    return _save(fig, out / "rate_vs_H.png")


def figure_floor(m: pd.DataFrame, table: pd.DataFrame, out: Path) -> Path:
    fig, axes, observers, integrators = _panels(m, height=4.0)
    for ax, observer, integrator, frame in _cells(m, axes, observers, integrators):
        for _, ordering, hold, part in _lines(frame):
            color, ls, marker = _style(integrator, ordering, hold)
            ok = part[(part["status"] == "ok") & ~part["diverged"].astype(bool)]
            row = table[(table["observer"] == observer) & (table["integrator"] == integrator)
                        & (table["ordering"] == ordering) & (table["hold"] == hold)]
            order = float(row["floor_order"].iloc[0]) if len(row) else math.nan
            ax.loglog(ok["step"], ok["floor"], marker, color=color, ms=4, ls="none", mfc="none",
                      label=f"{hold}, {ordering}: order {order:.2f}")
            ax.loglog(ok["step"], ok["theory_floor"], ls, color=color, lw=1)
        _label(ax, f"{observer}, {integrator} (markers: measured, lines: theory)",
               "error floor, RMS of ||e|| over the last 20 % (rad/s)", grid="both")
    fig.tight_layout()
    return _save(fig, out / "floor_vs_H.png")


def figure_stability(m: pd.DataFrame, out: Path) -> Path:
    fig, axes, observers, integrators = _panels(m)
    for ax, observer, integrator, frame in _cells(m, axes, observers, integrators):
        for _, ordering, hold, part in _lines(frame):
            color, ls, _ = _style(integrator, ordering, hold)
            ax.semilogx(part["step"], part["theory_rho"], ls, color=color, lw=1, label=f"{hold}, {ordering}")
            d = part["diverged"].astype(bool)
            ax.plot(part["step"][~d], part["theory_rho"][~d], "o", color=color, ms=3, mfc="none")
            ax.plot(part["step"][d], part["theory_rho"][d], "x", color=color, ms=6)
        ax.axhline(1.0, color="k", lw=0.8)
        ax.set_ylim(0.8, 1.6)
        _label(ax, f"{observer}, {integrator}: o measured stable, x diverged", "spectral radius of the sampled loop")
    fig.tight_layout()
    return _save(fig, out / "stability.png")


def _rate_configurations(m: pd.DataFrame):
    """Multi-rate sweeps: per scenario, ordering, hold and integrator, each rate configuration's
    rows by the slowest step H_c (nothing for a sweep at one rate)."""
    if "slowest_step" not in m.columns or m["slowest_step"].isna().all():
        return
    m = m.assign(rates=m["rates"].fillna("") if "rates" in m.columns else "")
    keys = ["scenario", "integrator", "ordering", "hold"]
    for key, frame in m[m["slowest_step"].notna()].groupby(keys, sort=False):
        yield dict(zip(keys, key)), [(rates, part.sort_values("slowest_step"))
                                     for rates, part in frame.groupby("rates", sort=True)]


def _stable_up_to(part: pd.DataFrame) -> tuple[float, float]:
    from .metrics import largest_stable_step

    steps, diverged = part["slowest_step"].to_numpy(float), part["diverged"].astype(bool).to_numpy()
    stable = largest_stable_step(steps, diverged)
    above = steps[diverged & (steps > (stable if math.isfinite(stable) else 0))]
    return stable, float(above.min()) if len(above) else math.nan


def _predicted_boundary_slowest(part: pd.DataFrame) -> float:
    column = "theory_boundary_slowest" if "theory_boundary_slowest" in part else "theory_boundary"
    values = part[column].dropna() if column in part else pd.Series(dtype=float)
    if column == "theory_boundary_slowest" and values.empty and "theory_boundary" in part:
        values = part["theory_boundary"].dropna()        # the one-rate configuration: H_c is the step
    return float(values.iloc[0]) if len(values) else math.nan


def figure_rates(m: pd.DataFrame, out: Path) -> Path | None:
    groups = list(_rate_configurations(m))
    if not groups:
        return None
    plt = _plt()
    fig, axes = plt.subplots(len(groups), 2, figsize=(11, 3.6 * len(groups)), squeeze=False)
    for (key, configurations), (ax_floor, ax_rho) in zip(groups, axes):
        for k, (rates, part) in enumerate(configurations):
            label = rates or "one rate"
            ok = part[(part["status"] == "ok") & ~part["diverged"].astype(bool)]
            ax_floor.loglog(ok["slowest_step"], ok["floor"], "os"[k % 2], color=f"C{k}", mfc="none", ls="none",
                            label=f"{label}: measured")
            if "theory_floor" in ok and ok["theory_floor"].notna().any():
                ax_floor.loglog(ok["slowest_step"], ok["theory_floor"], "-", color=f"C{k}", lw=1,
                                label=f"{label}: predicted (bias at the observer's step)")
            if "theory_rho" in part and part["theory_rho"].notna().any():
                ax_rho.semilogx(part["slowest_step"], part["theory_rho"], "-", color=f"C{k}", lw=1, label=label)
                d = part["diverged"].astype(bool)
                ax_rho.plot(part["slowest_step"][~d], part["theory_rho"][~d], "o", color=f"C{k}", ms=3, mfc="none")
                ax_rho.plot(part["slowest_step"][d], part["theory_rho"][d], "x", color=f"C{k}", ms=6)
        title = f"{key['scenario']}, {key['integrator']}, {key['ordering']}, {key['hold']}"
        ax_rho.axhline(1.0, color="k", lw=0.8)
        ax_rho.set_ylim(0.8, 1.6)
        _label(ax_floor, title, "error floor (rad/s)", grid="both")
        _label(ax_rho, f"{title}: o stable, x diverged", "spectral radius of the lifted loop")
        for ax in (ax_floor, ax_rho):
            ax.set_xlabel("slowest FMU's step H_c (s)")
    fig.tight_layout()
    return _save(fig, out / "rates_vs_Hc.png")


def _rates_section(m: pd.DataFrame, figure: Path | None) -> list[str]:
    groups = list(_rate_configurations(m))
    if not groups:
        return []
    lines = ["## Rates: the slowest FMU's step H_c and the observer's rate", "",
             "Each configuration against H_c, the step of the slowest FMU (the controller): at one rate every FMU "
             "exchanges at H_c; with `controller x10` the plant and the observer exchange at H_o = H_c / 10. "
             "Floor: as above, predicted with the hold bias at the observer's own step. Stability: measured, the "
             "largest swept H_c such that it and every smaller one did not diverge; predicted, the boundary of the "
             "lifted sampled loop (its map over H_c, spectral radius < 1) along H_c = m H_o.", "",
             "| scenario | ordering | hold | integrator | rates | H_c (s) | H_o (s) | floor measured | floor predicted | diverged |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    boundaries = []
    for key, configurations in groups:
        for rates, part in configurations:
            for _, r in part.iterrows():
                lines.append(f"| {key['scenario']} | {key['ordering']} | {key['hold']} | {key['integrator']} | "
                             f"{rates or 'one rate'} | {_g(r['slowest_step'])} | {_g(r['step'])} | "
                             f"{_g(r.get('floor', math.nan))} | {_g(r.get('theory_floor', math.nan))} | "
                             f"{'yes' if r['diverged'] else 'no'} |")
            stable, first = _stable_up_to(part)
            boundaries.append((key, rates, stable, first, _predicted_boundary_slowest(part)))
    lines += ["", "| scenario | ordering | hold | integrator | rates | measured stable up to H_c (s) | "
                  "first diverged H_c (s) | predicted boundary H_c (s) |",
              "|---|---|---|---|---|---|---|---|"]
    for key, rates, stable, first, predicted in boundaries:
        lines.append(f"| {key['scenario']} | {key['ordering']} | {key['hold']} | {key['integrator']} | "
                     f"{rates or 'one rate'} | {_g(stable)} | {_g(first)} | {_g(predicted)} |")
    if figure:
        lines += ["", "![rates](figures/rates_vs_Hc.png)"]
    return lines + [""]


def claim_ratios(m: pd.DataFrame) -> pd.DataFrame:
    """The paper's comparison: per step, ordering, hold and integrator, the reduced-order
    observer's velocity-error integral (``iae``) over each high-gain observer's whose pole is
    once or twice its own; empty when the sweep lacks either kind."""
    ok = m[(m["status"] == "ok") & ~m["diverged"].astype(bool)]
    keys = ["step", "ordering", "hold", "integrator"]
    rows = []
    for _, roo in ok[ok["kind"] == "roo"].groupby("observer"):
        pole = abs(float(roo["pole"].iloc[0]))
        for hgo_name, hgo in ok[ok["kind"] == "hgo"].groupby("observer"):
            multiple = abs(float(hgo["pole"].iloc[0])) / pole
            factor = next((k for k in CLAIM if abs(multiple - k) < 1e-9), None)
            if factor is None:
                continue
            both = roo[keys + ["observer", "iae"]].merge(hgo[keys + ["iae"]], on=keys, suffixes=("", "_hgo"))
            for _, r in both.iterrows():
                rows.append({**{k: r[k] for k in keys}, "reduced_order": r["observer"], "high_gain": hgo_name,
                             "pole_multiple": factor, "ratio": r["iae"] / r["iae_hgo"], "claim": CLAIM[factor]})
    return pd.DataFrame(rows)


def figure_claim(ratios: pd.DataFrame, out: Path) -> Path | None:
    if not len(ratios):
        return None
    plt = _plt()
    pairs = list(ratios.groupby(["reduced_order", "high_gain"], sort=False))
    integrators = sorted(ratios["integrator"].unique(), key=lambda s: s != "rk4")
    fig, axes = plt.subplots(len(integrators), len(pairs), figsize=(5.0 * len(pairs), 3.8 * len(integrators)),
                             squeeze=False)
    for c, ((roo, hgo), part) in enumerate(pairs):
        for r, integrator in enumerate(integrators):
            ax = axes[r, c]
            rows = part[part["integrator"] == integrator]
            for (ordering, hold), line in rows.groupby(["ordering", "hold"], sort=False):
                color, ls, marker = _style(integrator, ordering, hold)
                line = line.sort_values("step")
                ax.semilogx(line["step"], line["ratio"], ls, marker=marker, color=color, ms=3, lw=1, mfc="none",
                            label=f"{hold}, {ordering}")
            claim = float(part["claim"].iloc[0])
            ax.axhspan(claim * 0.9, claim * 1.1, color="0.85", zorder=0,
                       label=f"paper: about {'half' if claim == 0.5 else 'equal'} ({claim:g} +- 10 %)")
            ax.axvline(1e-3, color="k", lw=0.6, ls=":")
            ax.set_ylim(0, max(2.5, claim * 2))
            _label(ax, f"{roo} / {hgo}, {integrator}", "ratio of velocity-error integrals", legend=6)
    fig.tight_layout()
    return _save(fig, out / "claim_vs_H.png")


# ---------------------------------------------------------------------- report
def _g(x, fmt=".3g") -> str:
    return "–" if x is None or (isinstance(x, float) and not math.isfinite(x)) else format(x, fmt)


def _verdicts(table: pd.DataFrame) -> list[str]:
    lines = []
    for _, r in table.iterrows():
        name = f"{r['observer']}, {r['integrator']}, {r['ordering']}, {r['hold']}"
        lo, hi, pred = r["largest_stable_step"], r["first_diverged_step"], r["predicted_boundary"]
        if math.isfinite(pred):
            inside = (not math.isfinite(lo) or pred >= lo * 0.999) and (not math.isfinite(hi) or pred <= hi * 1.001)
            lines.append(f"- stability, {name}: predicted boundary {_g(pred)} s, measured stable up to "
                         f"{_g(lo)} s, first diverged {_g(hi)} s: "
                         + ("**agrees** (the prediction lies between them)" if inside else
                            "**disagrees** (" + ("diverged below the predicted boundary" if math.isfinite(hi)
                                                 and pred > hi else "stable above the predicted boundary") + ")"))
        ratio = r["floor_ratio_median"]
        if math.isfinite(ratio):
            ok = abs(ratio - 1) <= FLOOR_RATIO_TOL and abs(r["floor_order"] - r["predicted_floor_order"]) <= ORDER_TOL
            lines.append(f"- floor, {name}: measured order {_g(r['floor_order'], '.2f')}, predicted "
                         f"{_g(r['predicted_floor_order'], '.2f')}; measured/predicted floor median {_g(ratio, '.2f')} "
                         f"(range {_g(r['floor_ratio_min'], '.2f')} to {_g(r['floor_ratio_max'], '.2f')}) for "
                         f"H <= {FLOOR_FIT_MAX_STEP:g} s: " + ("**agrees**" if ok else "**disagrees**"))
    return lines


def _claim_section(ratios: pd.DataFrame, figure: Path | None) -> list[str]:
    """The paper's claim against H: the ratios at the step nearest to 1 ms and at the smallest."""
    if not len(ratios):
        return []
    lines = ["## The paper's claim against H", "",
             "Khelfi et al. (1996): for the same pole the reduced-order observer's velocity error is about half "
             "the high-gain observer's, and about equal when the high-gain poles are twice as large. Ratio of the "
             "integrals of ||dq_hat - dq|| over the run (reduced-order / high-gain), at the swept step nearest to "
             "the paper's H = 1 ms and at the smallest swept step; \"holds\" when within 10 % of the claim "
             "(0.5, 1.0).", "",
             "| reduced-order / high-gain | integrator | ordering | hold | H near 1 ms (s) | ratio | smallest H (s) | ratio | claim at 1 ms |",
             "|---|---|---|---|---|---|---|---|---|"]
    for (roo, hgo, integrator, ordering, hold), part in ratios.groupby(
            ["reduced_order", "high_gain", "integrator", "ordering", "hold"], sort=False):
        part = part.sort_values("step")
        near = part.iloc[int(np.argmin(np.abs(np.log(part["step"].to_numpy() / 1e-3))))]
        small = part.iloc[0]
        holds = abs(near["ratio"] / near["claim"] - 1) <= 0.1
        lines.append(f"| {roo} / {hgo} | {integrator} | {ordering} | {hold} | {_g(near['step'])} | "
                     f"{_g(near['ratio'])} | {_g(small['step'])} | {_g(small['ratio'])} | "
                     f"{'**holds**' if holds else '**fails**'} (claim {near['claim']:g}) |")
    if figure:
        lines += ["", "![claim](figures/claim_vs_H.png)"]
    return lines + [""]


def write_report(directory, out: Path | None = None) -> list[Path]:
    """Figures and report.md for the sweep in ``directory``; returns the written paths."""
    from .sweep import read_metrics

    from ..cosim.atomic import check_folder, check_output

    directory = Path(directory)
    m = read_metrics(directory)
    missing = [c for c in REQUIRED_COLUMNS if c not in m.columns]
    if missing:
        raise RobofmuError(f"{directory / 'metrics.csv'}: no column {', '.join(missing)} "
                           "(not the metrics.csv of a robofmu sweep)")
    if m["observer"].isna().all():
        raise RobofmuError(f"{directory}: metrics.csv has no observer runs to report on")
    m["diverged"] = m["diverged"].astype(str).str.lower().isin(("true", "1"))
    if "hold" not in m.columns:             # a sweep from before the holds: zero-order
        m["hold"] = "zero-order"
    m["hold"] = m["hold"].fillna("zero-order")
    out = Path(out) if out else directory
    figures = out / "figures"
    inputs = [directory / "metrics.csv"]
    check_folder(out, "--out")
    check_folder(figures)
    for name in ("report.md", "summary.csv", "claim.csv"):
        check_output(out / name, inputs=inputs)
    for name in FIGURES:
        check_output(figures / name, inputs=inputs)
    table = summary(m)
    paths = []
    error_fig = figure_error_vs_time(m, directory, figures)
    paths += [p for p in (error_fig,) if p]
    paths += [figure_rate(m, figures), figure_floor(m, table, figures), figure_stability(m, figures)]
    ratios = claim_ratios(m)
    claim_fig = figure_claim(ratios, figures)
    paths += [p for p in (claim_fig,) if p]

    n = len(m)
    counts = m["status"].value_counts().to_dict()
    lines = [
        f"# Discretization study: {', '.join(sorted(m['scenario'].unique()))}",
        "",
        f"{n} runs ({', '.join(f'{v} {k}' for k, v in counts.items())}); steps {_g(m['step'].min())} to "
        f"{_g(m['step'].max())} s; orderings {', '.join(sorted(m['ordering'].unique()))}; "
        f"holds {', '.join(m['hold'].unique())}; "
        f"integrators {', '.join(sorted(m['integrator'].dropna().unique()))}; stop {_g(m['stop'].max())} s.",
        "Generated by `robofmu report` from metrics.csv (definitions: `robofmu/study/metrics.py`, "
        "theory: `robofmu/study/theory.py` and each observer's `bias_coefficients`).",
        "",
        "## Largest stable step",
        "",
        "Measured: the largest swept H such that it and every smaller H did not diverge (failed, non-finite, "
        "or error at the end larger than in the first 20 %). Predicted: the largest H with spectral radius < 1 "
        "of the sampled closed loop linearized at the set-point, in the plan of that ordering and hold; "
        "Euler limit: 2/|pole| (observer alone).",
        "",
        "| observer | integrator | ordering | hold | measured stable up to (s) | first diverged (s) | predicted boundary (s) | Euler limit (s) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for _, r in table.iterrows():
        lines.append(f"| {r['observer']} | {r['integrator']} | {r['ordering']} | {r['hold']} | "
                     f"{_g(r['largest_stable_step'])} | "
                     f"{_g(r['first_diverged_step'])} | {_g(r['predicted_boundary'])} | {_g(r['euler_limit'])} |")
    lines += [
        "",
        "![stability](figures/stability.png)",
        "",
        "## Error floor against H",
        "",
        f"Floor: RMS of ||e|| over the last 20 % of the run. Prediction: the quasi-steady hold bias "
        f"b = beta_v q' + beta_a q'' (the observer's bias_coefficients) with the run's own q', q'' over the same window. "
        f"Orders fitted for H <= {FLOOR_FIT_MAX_STEP:g} s on the runs that did not diverge.",
        "",
        "| observer | integrator | ordering | hold | measured order | predicted order | measured / predicted (median, min, max) |",
        "|---|---|---|---|---|---|---|",
    ]
    for _, r in table.iterrows():
        lines.append(f"| {r['observer']} | {r['integrator']} | {r['ordering']} | {r['hold']} | "
                     f"{_g(r['floor_order'], '.2f')} | "
                     f"{_g(r['predicted_floor_order'], '.2f')} | {_g(r['floor_ratio_median'], '.2f')}, "
                     f"{_g(r['floor_ratio_min'], '.2f')}, {_g(r['floor_ratio_max'], '.2f')} |")
    lines += [
        "",
        "![floor](figures/floor_vs_H.png)",
        "",
        "## Convergence rate against H",
        "",
        "Measured: the decay rate fitted on the transient of joint 1's velocity error. Theory: the continuous-time "
        "rate (|N|, theta) and the same fit applied to the sampled linear observer error dynamics "
        "(exp(H A_obs) for rk4, I + H A_obs for Euler); for the double pole of the high-gain observer the fit of "
        "(1 + theta t) exp(-theta t) is slower than theta.",
        "",
        "| observer | integrator | ordering | hold | smallest H (s) | measured rate (1/s) | predicted fitted rate (1/s) | continuous rate (1/s) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for _, r in table.iterrows():
        lines.append(f"| {r['observer']} | {r['integrator']} | {r['ordering']} | {r['hold']} | {_g(r['smallest_step'])} | "
                     f"{_g(r['rate_1_smallest_step'])} | {_g(r['predicted_fitted_rate'])} | {_g(r['continuous_rate'])} |")
    lines += ["", "![rate](figures/rate_vs_H.png)", ""]
    rates_fig = figure_rates(m, figures)
    paths += [p for p in (rates_fig,) if p]
    lines += _rates_section(m, rates_fig)
    lines += _claim_section(ratios, claim_fig)
    if error_fig:
        lines += ["## Error against time", "", "![error](figures/error_vs_time.png)", ""]
    else:
        lines += ["## Error against time", "", "(run CSVs not present: re-run the sweep to draw this figure)", ""]
    lines += ["## Where measurement and theory agree", "",
              f"Thresholds: floors agree when the median measured/predicted ratio is within "
              f"{FLOOR_RATIO_TOL:.0%} of 1 and the orders within {ORDER_TOL}; a stability boundary agrees when "
              "the predicted boundary lies between the largest stable and the first diverged swept step.", ""]
    lines += _verdicts(table)
    failed = m[m["status"] != "ok"]
    if len(failed):
        lines += ["", "## Runs that did not finish", "", "| observer | integrator | ordering | hold | H (s) | reason |",
                  "|---|---|---|---|---|---|"]
        for _, r in failed.sort_values(["observer", "integrator", "ordering", "hold", "step"]).iterrows():
            lines.append(f"| {r['observer']} | {r['integrator']} | {r['ordering']} | {r['hold']} | {_g(r['step'])} | "
                         f"{str(r['reason'])[:160]} |")
    report = out / "report.md"
    from ..cosim.atomic import write_text

    write_text(report, "\n".join(lines) + "\n", inputs=inputs)
    write_text(out / "summary.csv", table.to_csv(index=False, float_format="%.6g"), inputs=inputs)
    if len(ratios):
        write_text(out / "claim.csv", ratios.to_csv(index=False, float_format="%.6g"), inputs=inputs)
    return [report, out / "summary.csv"] + ([out / "claim.csv"] if len(ratios) else []) + paths
