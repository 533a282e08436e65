"""Plots of result DataFrames (matplotlib, Agg backend: files only, no screen needed)."""
from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import pandas as pd  # noqa: E402

from ..errors import RobofmuError  # noqa: E402

# Khelfi (1996) figures: solid = reduced-order observer, dashed = theta 30, dotted = theta 60.
LINE_STYLES = ["-", "--", ":", "-.", (0, (5, 1)), (0, (1, 1))]


def overlay(runs: dict[str, pd.DataFrame], signals: list[str], out: Path, title: str = "",
            ylabel: str = "", xlim: tuple[float, float] | None = None) -> Path:
    """One axis per signal, every run overlaid (one line style per run); saved as PNG."""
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
    axes[-1, 0].set_xlabel("Time (s)")
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return out
