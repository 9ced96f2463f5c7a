"""How the nodes stop on SIGINT / SIGTERM: the handler only records the signal; the main loop stops.

Why not rclpy's own handlers (checked on the rclpy wheels): Python's default SIGINT handler
raises ``KeyboardInterrupt`` wherever the main thread is, including inside a
Python callback that rclpy's C++ called (a service, a timer, an event
handler), where pybind11 cannot propagate it: ``terminate called after
throwing an instance of 'pybind11::error_already_set'``, exit -6. And rclpy's
handlers shut the context down from another thread at once, so a callback
running at that moment fails in its next ``publish`` and the executor logs a
FATAL traceback.

The one signal mechanism is :mod:`mcsps_ros.stopping` (no ROS import): its
handler, put in by the console scripts' entry module before any heavy import
and again by ``run_node`` before ``rclpy.init`` (which is then told to install
no handlers), only records the signal, so no callback, write or C++ call is
ever cut; a second signal forces an exit (130). :class:`StoppingExecutor`
raises :class:`Interrupted` from its ``spin_once`` once a signal has arrived,
in plain Python between two callbacks, so every spin loop ends there; the node
then closes what it writes and the context is shut down after that.
Long computations outside the executor poll :func:`received`.
"""

from rclpy.executors import ExternalShutdownException
from rclpy.experimental import EventsExecutor

from .. import stopping
from ..stopping import SIGNALS, received, signal_name


class Interrupted(stopping.Stopped, ExternalShutdownException):
    """A SIGINT / SIGTERM asked the node to stop (an ``ExternalShutdownException``, as rclpy's would be)."""


def install(prog):
    """:func:`mcsps_ros.stopping.install`: record SIGINT and SIGTERM from now on (see there)."""
    return stopping.install(prog)


def check():
    """Raise :class:`Interrupted` if a signal has been received."""
    signum = received()
    if signum is not None:
        raise Interrupted(signum)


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
