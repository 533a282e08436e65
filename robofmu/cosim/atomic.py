"""Writing files atomically: a reader (or an interrupted run) never sees half a file."""
from __future__ import annotations

import os
import tempfile
from contextlib import contextmanager
from pathlib import Path


@contextmanager
def replacing(path, keep_mode_of: Path | None = None):
    """Yield a temporary path next to ``path``; when the block succeeds it replaces ``path``
    (``os.replace``), when it raises (also on Ctrl-C) it is removed.

    The file gets the usual permissions for new files (0666 less the umask; mkstemp's 0600
    would make results unreadable to others), or those of ``keep_mode_of``.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        yield Path(tmp)
        if keep_mode_of is not None:
            os.chmod(tmp, os.stat(keep_mode_of).st_mode & 0o7777)
        else:
            umask = os.umask(0)
            os.umask(umask)
            os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def write_text(path, text: str) -> None:
    with replacing(path) as tmp:
        tmp.write_text(text)
