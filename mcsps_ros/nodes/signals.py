"""How the nodes stop on SIGINT / SIGTERM: the handler only records the signal; the main loop stops.

Why not rclpy's own handlers (checked on these wheels, see
``../shared/reference/ros-from-wheels.md``): Python's default SIGINT handler
raises ``KeyboardInterrupt`` wherever the main thread is, including inside a
Python callback that rclpy's C++ called (a service, a timer, an event
handler), where pybind11 cannot propagate it: ``terminate called after
throwing an instance of 'pybind11::error_already_set'``, exit -6. And rclpy's
handlers shut the context down from another thread at once, so a callback
running at that moment fails in its next ``publish`` and the executor logs a
FATAL traceback.

Here :func:`install` (called first thing in a node's ``main``, before
``rclpy.init``, which is then told to install no handlers) puts in a handler
that appends the signal to a list and returns: it never raises, so no
callback, write or C++ call is ever cut. :class:`StoppingExecutor` raises
:class:`Interrupted` from its ``spin_once`` once a signal has arrived, in
plain Python between two callbacks, so every spin loop ends there; the node
then closes what it writes and the context is shut down after that.
Long computations outside the executor poll :func:`received`.

Not covered: the half second between the interpreter's start and ``main``
(imports), where Python's defaults still apply.
"""

import signal

from rclpy.executors import ExternalShutdownException
from rclpy.experimental import EventsExecutor

SIGNALS = (signal.SIGINT, signal.SIGTERM)
_received = []  # signal numbers, in arrival order


class Interrupted(ExternalShutdownException):
    """A SIGINT / SIGTERM asked the node to stop (an ``ExternalShutdownException``, as rclpy's would be)."""

    def __init__(self, signum):
        self.signum = signum
        self.signal_name = signal_name(signum)
        super().__init__(f"interrupted by {self.signal_name}")


def _record(signum, frame):
    _received.append(signum)  # nothing else: this may run inside any callback or write


def install():
    """Record SIGINT and SIGTERM from now on instead of acting on them (ignored signals stay ignored).

    Call before ``rclpy.init(signal_handler_options=SignalHandlerOptions.NO)``, from the main thread of a
    program (the handlers stay for the rest of the process); forgets signals recorded before.
    """
    _received.clear()
    for sig in SIGNALS:
        if signal.getsignal(sig) is not signal.SIG_IGN:  # a background job of a shell ignores SIGINT
            signal.signal(sig, _record)


def received():
    """The first SIGINT / SIGTERM received since :func:`install`, or ``None``."""
    return _received[0] if _received else None


def signal_name(signum):
    """``"SIGINT"`` for ``signal.SIGINT``, and so on."""
    return signal.Signals(signum).name


def check():
    """Raise :class:`Interrupted` if a signal has been received."""
    if _received:
        raise Interrupted(_received[0])


class StoppingExecutor:
    """rclpy's ``EventsExecutor`` whose ``spin_once`` raises :class:`Interrupted` once a signal has arrived.

    The check runs before and after the C++ call, never inside it, so the
    exception starts in Python code that called ``spin_once`` (a spin loop),
    not in a callback. Other methods are the ``EventsExecutor``'s.
    """

    def __init__(self, context=None):
        self._executor = EventsExecutor(context=context)

    def spin_once(self, timeout_sec=None):
        check()
        self._executor.spin_once(timeout_sec=timeout_sec)
        check()

    def __getattr__(self, name):
        return getattr(self._executor, name)


__all__ = ["SIGNALS", "Interrupted", "install", "received", "signal_name", "check", "StoppingExecutor"]
