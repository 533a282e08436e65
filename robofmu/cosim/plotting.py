"""Plots of result DataFrames (matplotlib, Agg backend: files only, no screen needed).

One style for every figure robofmu draws (``robofmu plot``, ``figures``, ``report``): the
time axis is labelled :data:`TIME_LABEL`, every other axis with its quantity and unit in
parentheses, and every figure is saved by :func:`save_figure` (atomically, only over a
regular file or nothing, in a format matplotlib knows, checked by :func:`figure_format`
before any work is done).
"""
from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import pandas as pd  # noqa: E402

from ..errors import RobofmuError  # noqa: E402
from .atomic import check_output, replacing  # noqa: E402

# Khelfi (1996) figures: solid = reduced-order observer, dashed = theta 30, dotted = theta 60.
LINE_STYLES = ["-", "--", ":", "-.", (0, (5, 1)), (0, (1, 1))]
TIME_LABEL = "t (s)"


def figure_format(out, what: str = "--out", inputs=()) -> str:
    """The format of a figure file from its extension (png, pdf, svg, ...), after checking
    that ``out`` may take it (:func:`robofmu.cosim.atomic.check_output`)."""
    from matplotlib.backend_bases import FigureCanvasBase

    check_output(out, what, inputs)
    suffix = Path(out).suffix.lower().lstrip(".")
    formats = sorted(FigureCanvasBase.get_supported_filetypes())
    if suffix not in formats:
        raise RobofmuError(f"{what} {out}: unknown figure format {('.' + suffix) if suffix else '(no extension)'} "
                           f"(expected one of {', '.join('.' + f for f in formats)})")
    return suffix


def save_figure(fig, out, dpi: int = 120, inputs=()) -> Path:
    """Save and close ``fig`` (atomically; the format from the extension). Saved without a
    creation date, so that the same figure gives the same bytes."""
    out = Path(out)
    fmt = figure_format(out, "", inputs)
    metadata = {"Creator": None} if fmt in ("svg", "svgz", "pdf") else None
    try:
        with replacing(out, inputs=inputs) as tmp:
            fig.savefig(tmp, format=fmt, dpi=dpi, metadata=metadata)
    finally:
        plt.close(fig)
    return out


def overlay(runs: dict[str, pd.DataFrame], signals: list[str], out: Path, title: str = "",
            ylabel: str = "", xlim: tuple[float, float] | None = None, inputs=()) -> Path:
    """One axis per signal, every run overlaid (one line style per run); saved by
    :func:`save_figure` (PNG, PDF, SVG, ... by the extension of ``out``)."""
    figure_format(out, "", inputs)
    for label, frame in runs.items():
        missing = [s for s in signals if s not in frame.columns]
        if missing:
            raise RobofmuError(f"{label}: no signal {', '.join(missing)} "
                               f"(has {', '.join(c for c in frame.columns if c != 'time')})")
    fig, axes = plt.subplots(len(signals), 1, figsize=(7.5, 2.6 * len(signals) + 0.6),
                             sharex=True, squeeze=False)
    for ax, signal in zip(axes[:, 0], signals):
        for k, (label, frame) in enumerate(runs.items()):
            ax.plot(frame["time"], frame[signal], linestyle=LINE_STYLES[k % len(LINE_STYLES)],
                    color="k" if len(runs) <= 3 else None, linewidth=1.2, label=label)
        ax.set_ylabel(ylabel or signal)
        if ylabel:
            ax.set_title(signal, fontsize=9)
        ax.grid(True, alpha=0.3)
        if xlim:
            ax.set_xlim(*xlim)
    axes[0, 0].legend(fontsize=8)
    axes[-1, 0].set_xlabel(TIME_LABEL)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return save_figure(fig, out, inputs=inputs)
