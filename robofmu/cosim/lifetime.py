"""Interrupts, and what a run leaves behind when it ends: nothing.

* **Signals** (:func:`install`, done by the CLI): SIGINT, SIGTERM and SIGHUP all raise
  :class:`Interrupted` (a ``KeyboardInterrupt`` that carries the signal number), so every
  ``finally`` runs (FMU instances freed, temporary files and folders removed, worker processes
  ended) and the CLI exits with 128 + the signal number: 130 for Ctrl-C, 143 for SIGTERM,
  129 for SIGHUP.
* **FMU calls** (:func:`deferred`): a Python exception raised inside an FMU's code would be
  caught by the FMU's own wrapper and reported as an FMU error ("fmi2DoStep failed ...
  KeyboardInterrupt"). While a deferred section runs (the master's run), a signal is only
  noted; :func:`check` raises it at the next safe point (the master checks between chunks of
  steps), and a failure that follows a noted signal is reported as the interrupt it is
  (:func:`take`). A second signal raises at once.
* **Where Python cannot raise** (a weakref callback or a ``__del__``, e.g. inside an import):
  an :class:`Interrupted` raised there would be printed as "Exception ignored" with a traceback
  and lost; :func:`install` puts a ``sys.unraisablehook`` in place that sends the signal again,
  so that it is raised where the program can handle it (:func:`raise_again`).
* **Scratch folders** (:func:`scratch_dir`): temporary folders ``robofmu_<what>_...`` (FMUs
  unzipped for a run, a sweep's FMU copies, ...), each locked (``flock`` on the folder) by the
  process that made it, for its lifetime, and removed when it ends. The lock dies with the
  process, so a folder left by a process that was killed with SIGKILL is found unlocked and
  removed by the next robofmu command (:func:`reap`, called by the CLI), and a worker whose
  parent was killed removes the parent's folders before it exits (:func:`remove_scratch`).
* **Child processes** (:func:`die_with_parent`, :func:`tied_to_us` for programs started by
  :mod:`subprocess`): a worker or helper process asks the kernel for a signal when its parent
  dies (Linux ``PR_SET_PDEATHSIG``; elsewhere a watcher thread), so no process outlives the
  command that started it.
"""
from __future__ import annotations

import fcntl
import os
import shutil
import signal
import sys
import tempfile
import threading
import time
from contextlib import contextmanager
from pathlib import Path

SIGNALS = tuple(s for s in (getattr(signal, "SIGINT", None), getattr(signal, "SIGTERM", None),
                            getattr(signal, "SIGHUP", None)) if s is not None)
SCRATCH_PREFIX = "robofmu_"
_MARK = ".robofmu-scratch"       # only folders made by scratch_dir are ever reaped


class Interrupted(KeyboardInterrupt):
    """An interrupt by a signal (SIGINT, SIGTERM, SIGHUP); ``exit_status`` is 128 + its number."""

    def __init__(self, signum: int = signal.SIGINT):
        super().__init__(signal.Signals(signum).name)
        self.signum = signum

    @property
    def exit_status(self) -> int:
        return 128 + self.signum


def exit_status(interrupt: BaseException) -> int:
    """128 + the signal number of an interrupt (130 for a plain KeyboardInterrupt)."""
    return getattr(interrupt, "exit_status", 128 + signal.SIGINT)


# ------------------------------------------------------------------------- signals
_state = {"depth": 0, "pending": None}


def handle(signum, frame=None):
    """The signal handler (see the module docstring); a worker process calls it from its own."""
    if _state["depth"]:
        if _state["pending"] is None:
            _state["pending"] = signum      # inside FMU calls: raised at the next check()
            return
        raise Interrupted(signum)           # a second signal: at once (it stays noted: see take())
    raise Interrupted(signum)


def install(signals=SIGNALS) -> dict:
    """Turn ``signals`` into :class:`Interrupted` (from the main thread; a no-op elsewhere);
    returns the handlers they had, for :func:`restore`."""
    if threading.current_thread() is not threading.main_thread():
        return {}
    sys.unraisablehook = raise_again
    return {signum: signal.signal(signum, handle) for signum in signals}


def raise_again(unraisable) -> None:
    """``sys.unraisablehook``: an :class:`Interrupted` that the handler raised where Python
    cannot propagate it (a weakref callback, a ``__del__``) is sent again as its signal, to be
    raised at the next point that can (a lost Ctrl-C would let a run or sweep carry on);
    anything else is reported as Python does."""
    if isinstance(unraisable.exc_value, Interrupted):
        # from another thread, a moment later: a signal sent from here would be handled, and its
        # exception raised, inside this hook, where it is lost once more
        pid, signum = os.getpid(), unraisable.exc_value.signum
        threading.Timer(0.001, os.kill, (pid, signum)).start()
        return
    sys.__unraisablehook__(unraisable)


def restore(previous: dict) -> None:
    """Put back the handlers :func:`install` replaced."""
    for signum, handler in previous.items():
        signal.signal(signum, handler if handler is not None else signal.SIG_DFL)


def take() -> int | None:
    """The signal noted inside a deferred section (forgotten now), or None: a failure that
    follows one is the interrupt's doing."""
    signum, _state["pending"] = _state["pending"], None
    return signum


def check() -> None:
    """Raise the signal noted inside a deferred section, if any."""
    signum = _state["pending"]
    if signum is not None:
        _state["pending"] = None
        raise Interrupted(signum)


@contextmanager
def deferred():
    """A section of FMU calls: a signal is noted, raised by :func:`check` or when the section
    ends (see the module docstring). Where the CLI did not :func:`install` the handlers (a
    library user), Ctrl-C is deferred for the section all the same."""
    restore = None
    if (threading.current_thread() is threading.main_thread()
            and signal.getsignal(signal.SIGINT) is signal.default_int_handler):
        restore = signal.signal(signal.SIGINT, handle)
    _state["depth"] += 1
    try:
        yield
    except KeyboardInterrupt:
        if _state["depth"] == 1:
            take()                      # the interrupt is on its way out already
        raise
    except BaseException as error:
        if _state["depth"] == 1 and _state["pending"] is not None:
            raise Interrupted(take()) from error    # a failure that followed the signal
        raise
    finally:
        _state["depth"] -= 1
        if restore is not None:
            signal.signal(signal.SIGINT, restore)
    if _state["depth"] == 0:
        check()


# ----------------------------------------------------------------- scratch folders
_owned: list[tuple[str, int]] = []      # (folder, pid of the process that made it)


@contextmanager
def scratch_dir(what: str, folder=None, prefix: str = SCRATCH_PREFIX):
    """A temporary folder ``<prefix><what>_...`` in ``folder`` (default: the temporary folder),
    locked while it lives and removed when the block ends (see the module docstring)."""
    path = Path(tempfile.mkdtemp(prefix=f"{prefix}{what}_", dir=folder))
    fd = os.open(path, os.O_RDONLY)
    entry = (str(path), os.getpid())
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX)
            (path / _MARK).touch()      # reapable once unlocked (a file system without locks: never)
        except OSError:
            pass
        _owned.append(entry)
        yield path
    finally:
        if entry in _owned:
            _owned.remove(entry)
        shutil.rmtree(path, ignore_errors=True)
        os.close(fd)


def reap(folder=None, prefix: str = SCRATCH_PREFIX, files: bool = False, suffix: str = "",
         min_age: float = 0.0) -> list[Path]:
    """Remove the scratch folders ``prefix*`` in ``folder`` (default: the temporary folder) that
    no live process holds locked (their owner was killed); with ``files``, the temporary files
    ``prefix*suffix`` at least ``min_age`` seconds old instead (robofmu.cosim.atomic's). Returns
    what was removed."""
    folder = Path(folder or tempfile.gettempdir())
    removed = []
    try:
        candidates = [p for p in folder.iterdir() if p.name.startswith(prefix) and p.name.endswith(suffix)]
    except OSError:
        return removed
    for path in candidates:
        try:
            info = path.lstat()
            if files:
                wanted = path.is_file() and time.time() - info.st_mtime >= min_age
            else:   # the mark is made after the owner's lock is taken: one without it is being made
                wanted = path.is_dir() and not path.is_symlink() and (path / _MARK).is_file()
            if not wanted or info.st_uid != os.getuid():
                continue
            fd = os.open(path, os.O_RDONLY)
        except OSError:
            continue
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(fd)
            continue
        if files:
            path.unlink(missing_ok=True)
        else:
            shutil.rmtree(path, ignore_errors=True)
        os.close(fd)
        removed.append(path)
    return removed


def remove_scratch(inherited: bool = False) -> None:
    """Before a process ends without unwinding (``os._exit``): remove its own scratch folders
    and, with ``inherited`` (a child whose parent died: the parent cannot do it any more), those
    it inherited from its parent."""
    for path, owner in list(_owned):
        if owner == os.getpid() or inherited:
            shutil.rmtree(path, ignore_errors=True)


# ------------------------------------------------------------------- child processes
def die_with_parent(parent: int | None = None, signum: int = signal.SIGTERM) -> None:
    """Ask for ``signum`` when the parent process (pid ``parent``, default the current one)
    dies; the signal comes at once if it is already gone."""
    parent = os.getppid() if parent is None else parent
    try:
        import ctypes

        PR_SET_PDEATHSIG = 1
        watched = ctypes.CDLL(None).prctl(PR_SET_PDEATHSIG, int(signum), 0, 0, 0) == 0
    except (OSError, AttributeError):
        watched = False
    if not watched:
        def watch():
            while os.getppid() == parent:
                time.sleep(0.5)
            os.kill(os.getpid(), signum)

        threading.Thread(target=watch, name="robofmu-parent-watch", daemon=True).start()
    if os.getppid() != parent:      # the parent died before the request took effect
        os.kill(os.getpid(), signum)


def tied_to_us():
    """A ``preexec_fn`` for :mod:`subprocess`: the child (any program) is killed when this
    process dies, however it dies."""
    parent = os.getpid()
    return lambda: die_with_parent(parent, signal.SIGKILL)
