"""Whatever a test run started dies with it, even when the run itself is killed with SIGKILL.

Every process a test run starts inherits its environment, and conftest.py puts a token of the run in it
(:data:`RUN_TOKENS`, one token per pytest process: an xdist worker has its controller's and its own). A
node in a session of its own, a grandchild whose parent died, a process a test started by hand: all of
them carry the token in ``/proc/<pid>/environ``, which no later ``setenv`` changes.

``python reaper.py TOKEN PID`` (started by conftest.py, in a session of its own) waits for process ``PID``
to exit, on a pidfd (an event: no polling, no pipe a forked child could hold open), then SIGKILLs every
process whose environment holds ``TOKEN``, until none is left, and exits. :func:`kill_run` does the
same in-process, at the normal end of a run.
"""

import os
import select
import signal
import sys

RUN_TOKENS = "MCSPS_TEST_RUN_TOKENS"   # colon-separated tokens of the test runs a process belongs to
_VARIABLE = RUN_TOKENS.encode() + b"="


def holders(token):
    """Pids (other than this one) whose initial environment names ``token`` in :data:`RUN_TOKENS`."""
    token = token.encode()
    found = []
    for entry in os.listdir("/proc"):
        if not entry.isdigit() or int(entry) == os.getpid():
            continue
        try:
            with open(f"/proc/{entry}/environ", "rb") as f:
                environ = f.read()
        except OSError:
            continue  # gone meanwhile, a zombie, or another user's
        for variable in environ.split(b"\0"):
            if variable.startswith(_VARIABLE) and token in variable[len(_VARIABLE):].split(b":"):
                found.append(int(entry))
                break
    return found


def kill_run(token, rounds=100):
    """SIGKILL every process of run ``token`` until a scan finds none (a dying parent may still fork)."""
    killed = 0
    for _ in range(rounds):
        pids = holders(token)
        if not pids:
            break
        for pid in pids:
            try:
                os.kill(pid, signal.SIGKILL)
                killed += 1
            except OSError:
                pass
    return killed


def wait_for_exit(pid):
    """Return once process ``pid`` has exited (at once if it has already: this reaper is its child, so a
    parent pid other than ``pid`` means it is gone)."""
    try:
        fd = os.pidfd_open(pid)
    except (OSError, AttributeError):
        fd = None
    if os.getppid() != pid:
        return
    if fd is None:  # no pidfd (a kernel before 5.3): the parent's death reparents this process
        while os.getppid() == pid:
            select.select([], [], [], 0.5)
        return
    poller = select.poll()
    poller.register(fd, select.POLLIN)
    poller.poll()


def main(argv):
    token, pid = argv[1], int(argv[2])
    signal.signal(signal.SIGINT, signal.SIG_IGN)   # a terminal's Ctrl-C is for the run; this outlives it
    wait_for_exit(pid)
    kill_run(token)


if __name__ == "__main__":
    main(sys.argv)
