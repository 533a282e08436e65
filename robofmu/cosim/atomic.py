"""Writing results: atomically, and only where a result belongs.

Every file robofmu writes (result CSVs, SSP archives, figures, metrics, reports, FMUs) goes
through :func:`replacing`, which

* writes a temporary file next to the target and moves it over the target with
  ``os.replace`` only when it is complete, so a reader (or an interrupted run) never sees
  half a file; the temporary file is removed on any failure or interrupt, and has no name
  while it is written where Linux allows (so a process killed with SIGKILL leaves none);
  elsewhere one left by a killed process is removed by the next write of the same target;
* checks the target first (:func:`check_output`): it may be a regular file or nothing. A
  symbolic link is followed to the regular file it names (the link stays, the file it points
  to is replaced) and refused when it dangles or names anything else; a directory, FIFO,
  device or socket is refused and left untouched; and the target is never one of the run's
  own inputs (its scenario, its FMUs, the CSVs it reads), also not through another link.

Commands call :func:`check_output` on their output paths before they start working, so bad
output paths cost nothing and leave nothing; ``-`` (:data:`STDOUT`) is standard output
where a command offers it.
"""
from __future__ import annotations

import fcntl
import os
import stat
import sys
import tempfile
from contextlib import contextmanager
from pathlib import Path

from ..errors import RobofmuError
from .lifetime import reap

STDOUT = "-"
STALE_SECONDS = 5.0    # a temporary file this old and unlocked was left by a killed process

_KINDS = ((stat.S_ISDIR, "directory"), (stat.S_ISFIFO, "FIFO (named pipe)"), (stat.S_ISCHR, "character device"),
          (stat.S_ISBLK, "block device"), (stat.S_ISSOCK, "socket"))


def _kind(mode: int) -> str:
    return next((name for test, name in _KINDS if test(mode)), "special file")


def _label(path, what: str) -> str:
    return f"{what} {path}" if what else str(path)


def check_output(path, what: str = "", inputs=()) -> Path:
    """The file a result for ``path`` will replace (``path`` itself, or the regular file a
    symbolic link names); raises a one-line :class:`RobofmuError` when ``path`` may not take
    a result (see the module docstring). ``what`` names the option in messages (``--out``);
    ``inputs`` are the run's input files. Creates nothing."""
    if not str(path).strip():
        raise RobofmuError(f"{what or 'output'} '': expected a file name")
    path = Path(path)
    label = _label(path, what)
    target = path
    if path.is_symlink():
        target = Path(os.path.realpath(path))
        if not target.exists():
            raise RobofmuError(f"{label}: a symbolic link to {target}, which does not exist "
                               "(a result replaces a regular file or nothing)")
    try:
        mode = target.stat().st_mode
    except FileNotFoundError:
        mode = None
    except OSError as error:
        raise RobofmuError(f"{label}: cannot be written ({error.strerror})") from None
    if mode is not None and not stat.S_ISREG(mode):
        via = f" (through the link to {target})" if target != path else ""
        raise RobofmuError(f"{label}: is a {_kind(mode)}{via}, not a regular file; left untouched")
    if mode is None:
        _creatable(target, label)
    else:
        for source in inputs:
            try:
                same = source is not None and os.path.samefile(target, source)
            except OSError:
                same = False
            if same:
                raise RobofmuError(f"{label}: is one of this run's inputs ({source}); choose another output")
    return target


def check_folder(path, what: str = "") -> Path:
    """A folder a command writes into: an existing folder, or a path where one can be created
    (raises a one-line :class:`RobofmuError` otherwise). Creates nothing."""
    if not str(path).strip():
        raise RobofmuError(f"{what or 'folder'} '': expected a folder")
    path = Path(path)
    label = _label(path, what)
    if path.exists():
        if not path.is_dir():
            raise RobofmuError(f"{label}: is a {_kind(path.stat().st_mode) if not path.is_file() else 'file'}, "
                               "not a folder")
        return path
    if path.is_symlink():
        raise RobofmuError(f"{label}: a symbolic link to {os.path.realpath(path)}, which does not exist")
    _creatable(path, label)
    return path


def _creatable(path: Path, label: str) -> None:
    """``path`` (which does not exist) can be made: its nearest existing ancestor is a folder
    we may write into."""
    folder = path.parent
    while not folder.exists() and folder != folder.parent:
        folder = folder.parent
    if not folder.is_dir():
        raise RobofmuError(f"{label}: {folder} is not a folder")
    if not os.access(folder, os.W_OK | os.X_OK):
        raise RobofmuError(f"{label}: cannot write into {folder} (permission denied)")


def _unnamed(folder: Path) -> int | None:
    """An unnamed file in ``folder`` (Linux ``O_TMPFILE``: nothing to leave behind if the process
    is killed), or None where the system or file system has none."""
    flag = getattr(os, "O_TMPFILE", None)
    if flag is None or not Path("/proc/self/fd").is_dir():
        return None
    try:
        return os.open(folder, flag | os.O_RDWR, 0o666)
    except OSError:
        return None


@contextmanager
def replacing(path, keep_mode_of: Path | None = None, inputs=()):
    """Yield a temporary path whose file, when the block succeeds, replaces the file ``path``
    names (see :func:`check_output`); when the block raises (also on Ctrl-C) it is removed.

    The temporary file is unnamed where Linux allows (``O_TMPFILE``; the path yielded is
    ``/proc/self/fd/N``) and gets a name next to the target only for the ``os.replace`` that
    moves it into place, so that even a process killed with SIGKILL leaves nothing; elsewhere
    it is a named ``.<name>.*.tmp`` file, locked while written (:func:`robofmu.cosim.lifetime.reap`).
    The file gets the usual permissions for new files (0666 less the umask; mkstemp's 0600
    would make results unreadable to others), or those of ``keep_mode_of``.
    """
    target = check_output(path, inputs=inputs)
    target.parent.mkdir(parents=True, exist_ok=True)
    prefix = f".{target.name}."
    reap(target.parent, prefix, files=True, suffix=".tmp", min_age=STALE_SECONDS)   # left by a killed writer
    fd = _unnamed(target.parent)
    if fd is not None:
        try:
            yield Path(f"/proc/self/fd/{fd}")
            if keep_mode_of is not None:
                os.fchmod(fd, os.stat(keep_mode_of).st_mode & 0o7777)
            check_output(path, inputs=inputs)      # still a regular file or nothing
            named = target.parent / f"{prefix}{os.urandom(4).hex()}.tmp"
            folder = os.open(target.parent, os.O_RDONLY)
            try:   # linkat(AT_SYMLINK_FOLLOW) of the /proc link names the unnamed file
                os.link(f"/proc/self/fd/{fd}", named.name, src_dir_fd=folder, dst_dir_fd=folder,
                        follow_symlinks=True)
            finally:
                os.close(folder)
            try:
                os.replace(named, target)
            except BaseException:
                named.unlink(missing_ok=True)
                raise
        finally:
            os.close(fd)
        return
    fd, tmp = tempfile.mkstemp(prefix=prefix, suffix=".tmp", dir=target.parent)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)        # alive (robofmu.cosim.lifetime.reap)
        yield Path(tmp)
        if keep_mode_of is not None:
            os.chmod(tmp, os.stat(keep_mode_of).st_mode & 0o7777)
        else:
            umask = os.umask(0)
            os.umask(umask)
            os.chmod(tmp, 0o666 & ~umask)
        check_output(path, inputs=inputs)      # still a regular file or nothing
        os.replace(tmp, target)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    finally:
        os.close(fd)


@contextmanager
def writing(path, inputs=()):
    """Like :func:`replacing`, and ``path`` may be :data:`STDOUT`: the block writes a
    temporary file that is copied to standard output when it succeeds."""
    if str(path) != STDOUT:
        with replacing(path, inputs=inputs) as tmp:
            yield tmp
        return
    from .lifetime import scratch_dir

    with scratch_dir("stdout") as folder:
        tmp = folder / "out"
        yield tmp
        sys.stdout.flush()
        with open(tmp, "rb") as source:
            out = getattr(sys.stdout, "buffer", None)
            if out is None:
                sys.stdout.write(source.read().decode())
            else:
                while chunk := source.read(1 << 20):
                    out.write(chunk)
                out.flush()


def write_text(path, text: str, inputs=()) -> None:
    with replacing(path, inputs=inputs) as tmp:
        tmp.write_text(text)
