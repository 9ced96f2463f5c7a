"""How every executable of the package stops on SIGINT / SIGTERM: the one signal mechanism (no ROS, no numpy).

The handler :func:`install` puts in only records the signal: it never
raises, so no callback, write or C++ call is ever cut. The program polls
:func:`received` (or :func:`check`, which raises :class:`Stopped`) where
stopping is safe, closes what it writes, and exits with its documented status.

Two cases exit at once instead (status :data:`EXIT_FORCED`, 130), with one
line on stderr and ``os._exit``, so nothing in Python runs after it:

- a **second** signal (``<prog>: second SIGINT: exiting now``) at least
  :data:`SAME_REQUEST_SECONDS` after the first: the user insists, for
  instance while the first is only recorded during a long computation or a
  blocking call (one sooner is the first one relayed: ``ros2 launch`` and
  ``fleet`` pass the terminal's Ctrl-C on to their children, which got it
  already);
- the **first** signal inside :func:`prompt_exit` (``<prog>: SIGINT while
  <what>: exiting``), around work that writes nothing, such as compiling the
  kernels, which polls nothing for a minute.

A forced exit waits for the end of a :func:`deferred_exit` block (an atomic
write's last steps), so even then a file is either whole under its final
name or absent. Inside :func:`raising`, the first signal raises
``KeyboardInterrupt`` instead (pure Python loops that poll nothing).

Ignored signals stay ignored (a background job of a shell ignores SIGINT).
Handlers run in the main thread, between two bytecodes; the exit line goes
out with ``os.write`` because the handler may have interrupted a write to
``sys.stderr`` itself.
"""

import contextlib
import os
import signal
import sys
import time

SIGNALS = (signal.SIGINT, signal.SIGTERM)
EXIT_FORCED = 130  # status of a forced exit (second signal, or a signal inside prompt_exit)
# A signal this soon after the first is the same request relayed, not a second one: on Ctrl-C the terminal
# signals the whole process group and a supervisor in it (ros2 launch, fleet) then signals its children again.
SAME_REQUEST_SECONDS = 1.0

_received = []     # signal numbers, in arrival order
_arrivals = []     # their time.monotonic() at arrival
_prog = ["mcsps_ros"]  # the program name the exit lines start with
_prompt = []       # what prompt_exit blocks are doing, innermost last
_deferred = [0]    # depth of deferred_exit blocks
_pending = []      # the exit line of a forced exit waiting for the deferred_exit blocks to end
_raising = [0]     # depth of raising blocks


class Stopped(Exception):
    """A SIGINT / SIGTERM asked the program to stop; ``signum`` and ``signal_name`` say which."""

    def __init__(self, signum):
        self.signum = signum
        self.signal_name = signal_name(signum)
        super().__init__(f"interrupted by {self.signal_name}")


def signal_name(signum):
    """``"SIGINT"`` for ``signal.SIGINT``, and so on."""
    return signal.Signals(signum).name


def _exit_now(line, status=EXIT_FORCED):
    if _deferred[0]:
        if not _pending:
            _pending.append((line, status))
        return
    for stream in (sys.stdout, sys.stderr):  # what the program printed before: best effort
        try:
            stream.flush()
        except Exception:  # a reentrant call (the handler cut a write to this stream), a closed stream
            pass
    try:
        os.write(2, (line + "\n").encode())
    finally:
        os._exit(status)


def record(signum, frame=None):
    """The handler: record ``signum``; exit if that is forced (see the module's docstring); raise inside
    :func:`raising` for the first. Programs with handlers of their own call it to count a signal the same way."""
    now = time.monotonic()
    _received.append(signum)  # nothing else unless the exit is forced: this may run inside any callback or write
    _arrivals.append(now)
    if _prompt:
        what, status = _prompt[-1]
        _exit_now(f"{_prog[0]}: {signal_name(signum)} while {what}: exiting", status)
    elif len(_received) >= 2 and now - _arrivals[0] >= SAME_REQUEST_SECONDS:
        force_exit(signum)
    elif _raising[0] and len(_received) == 1:
        raise KeyboardInterrupt


def force_exit(signum):
    """Exit now as on a second signal: ``<prog>: second <SIGNAL>: exiting now``, status 130 (after the
    :func:`deferred_exit` blocks in progress)."""
    _exit_now(f"{_prog[0]}: second {signal_name(signum)}: exiting now")


def installed():
    """True if this module's handler is in place for SIGINT or SIGTERM."""
    return any(signal.getsignal(sig) is record for sig in SIGNALS)


def install(prog):
    """From now on SIGINT and SIGTERM are recorded, never raised; a second one forces an exit (status 130).

    ``prog`` names the program in the exit lines. Call from the main thread.
    Signals recorded before (by an earlier :func:`install` still in place, such
    as the console scripts' entry module) are kept. Returns a function that
    puts back the handlers this call replaced (nothing if ours were in place
    already) and forgets the signals recorded since, for a ``main()`` called
    in-process that must leave its caller's handlers as they were.
    """
    _prog[0] = prog
    if installed():
        return lambda: None
    _received.clear()
    _arrivals.clear()
    previous = {}
    for sig in SIGNALS:
        before = signal.getsignal(sig)
        if before is not signal.SIG_IGN:  # ignored stays ignored
            previous[sig] = before
            signal.signal(sig, record)

    def restore():
        for sig, before in previous.items():
            signal.signal(sig, signal.SIG_DFL if before is None else before)
        _received.clear()
        _arrivals.clear()
    return restore


def received():
    """The first SIGINT / SIGTERM received since :func:`install`, or ``None``."""
    return _received[0] if _received else None


def check():
    """Raise :class:`Stopped` if a signal has been received."""
    if _received:
        raise Stopped(_received[0])


@contextlib.contextmanager
def prompt_exit(what: str, status: int = EXIT_FORCED):
    """While inside, the first signal prints ``<prog>: <SIGNAL> while <what>: exiting`` and exits at once.

    For work that writes nothing and polls nothing (compiling the kernels,
    importing the modules): stopping there loses nothing, and waiting for it
    to end could take a minute. ``status``: the exit status (130; the console
    scripts give a node that only serves its documented 0 while it imports).
    A signal recorded before the block is entered exits at its start.
    Without :func:`install` in place it changes nothing (Python's defaults apply).
    """
    if _received and installed():
        _exit_now(f"{_prog[0]}: {signal_name(_received[0])} while {what}: exiting", status)
    _prompt.append((what, status))
    try:
        yield
    finally:
        _prompt.pop()


@contextlib.contextmanager
def raising():
    """While inside, the first signal raises ``KeyboardInterrupt`` where the main thread is; a second one exits.

    For pure Python programs that poll nothing (``train``'s search loop,
    ``report``) and whose files are written atomically (an interrupted write
    removes its temporary): Python's own behaviour for SIGINT, extended to
    SIGTERM. :func:`received` says which signal it was. A signal recorded
    before the block is entered raises at its start.
    """
    if _received and installed():
        raise KeyboardInterrupt
    _raising[0] += 1
    try:
        yield
    finally:
        _raising[0] -= 1


@contextlib.contextmanager
def deferred_exit():
    """A forced exit (second signal, :func:`prompt_exit`) arriving inside waits for the block's end.

    For the few system calls that must not be cut (a temporary file's
    ``fsync`` and ``os.replace``, its removal): the block must be short.
    """
    _deferred[0] += 1
    try:
        yield
    finally:
        _deferred[0] -= 1
        if not _deferred[0] and _pending:
            _exit_now(*_pending[0])


__all__ = ["SIGNALS", "EXIT_FORCED", "SAME_REQUEST_SECONDS", "Stopped", "signal_name", "installed", "install",
           "received", "check", "record", "force_exit", "prompt_exit", "raising", "deferred_exit"]
