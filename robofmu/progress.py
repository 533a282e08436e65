"""Progress of the commands that take a while (``figures``, ``bench``), on standard error: a
tqdm bar on a terminal, else one line per finished item (``robofmu figures: 3/16 khelfi_p2p_hgo30
(4.2 s)``), so a log shows that work goes on."""
from __future__ import annotations

import sys
import time


class Progress:
    """``advance(label)`` after each of ``total`` items; use as a context manager."""

    def __init__(self, command: str, total: int, unit: str = "item", stream=None):
        self.command, self.total, self.done = command, total, 0
        self.stream = stream or sys.stderr
        self.started = time.perf_counter()
        self.bar = None
        if getattr(self.stream, "isatty", lambda: False)():
            from tqdm import tqdm

            self.bar = tqdm(total=total, desc=f"robofmu {command}", unit=unit, leave=False, file=self.stream)

    def advance(self, label: str) -> None:
        self.done += 1
        if self.bar is not None:
            self.bar.set_postfix_str(label, refresh=False)
            self.bar.update(1)
        else:
            print(f"robofmu {self.command}: {self.done}/{self.total} {label} "
                  f"({time.perf_counter() - self.started:.1f} s)", file=self.stream, flush=True)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
            self.bar = None

    def __enter__(self) -> "Progress":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def nothing(label: str) -> None:
    """The ``advance`` of no progress display."""
