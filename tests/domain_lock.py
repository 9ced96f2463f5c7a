"""A ROS domain id that no other concurrent test run can hold: an exclusive ``flock`` per id.

Each id has a lock file in one fixed folder shared by every run on the machine
(:data:`LOCK_DIR`); a run takes the first id whose file it can lock and keeps the
lock (an open file) until its process exits, when the kernel releases it, even
after a crash or SIGKILL. No stale locks, no cleanup.
"""

import errno
import fcntl
import os
import tempfile

LOCK_DIR = os.path.join(tempfile.gettempdir(), "mcsps_ros_test_domains")
# Valid ROS 2 domain ids with the default port mapping are 0..101 on Linux. 0 is left out: it is the
# default domain of every ROS process started without ROS_DOMAIN_ID, and a test run there would see them.
DOMAIN_IDS = range(1, 102)


class NoFreeDomain(RuntimeError):
    """Every candidate id is held by another run (or the lock folder cannot be used)."""


def _open_lock(folder, domain_id):
    """``(fd, writable)`` of the lock file of ``domain_id``; ``(None, False)`` if this user cannot open it."""
    path = os.path.join(folder, f"domain_{domain_id}.lock")
    try:
        fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o666)
    except PermissionError:
        try:  # another user's file: a read-only descriptor can still take the lock
            return os.open(path, os.O_RDONLY | os.O_CLOEXEC), False
        except OSError:
            return None, False
    try:
        os.fchmod(fd, 0o666)  # lockable by every user (umask would leave it 0o644)
    except PermissionError:
        pass
    return fd, True


def _try_lock(fd):
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        return True
    except OSError as exc:
        if exc.errno in (errno.EWOULDBLOCK, errno.EAGAIN):
            return False
        raise


def _holder(folder, domain_id):
    try:
        with open(os.path.join(folder, f"domain_{domain_id}.lock")) as f:
            return f.read().strip() or "unknown"
    except OSError:
        return "unknown"


def acquire(ids=DOMAIN_IDS, folder=LOCK_DIR, wanted=None):
    """Lock and return ``(domain_id, fd)``; keep ``fd`` open for as long as the id is in use.

    ``wanted``: take exactly this id (an explicit override) or fail; otherwise the first free one of ``ids``.
    Raises :class:`NoFreeDomain` with a message saying what to do.
    """
    os.makedirs(folder, exist_ok=True)
    try:
        os.chmod(folder, 0o1777)  # every user's runs share it (sticky, like /tmp)
    except PermissionError:
        pass                      # created by another user, who made it shared
    for domain_id in ([wanted] if wanted is not None else ids):
        fd, writable = _open_lock(folder, domain_id)
        if fd is None:
            continue
        if _try_lock(fd):
            if writable:  # who holds it, for the error message of a run that wants it
                os.ftruncate(fd, 0)
                os.write(fd, f"pid {os.getpid()}\n".encode())
            return domain_id, fd
        os.close(fd)
    if wanted is not None:
        raise NoFreeDomain(f"ROS domain {wanted} (MCSPS_TEST_DOMAIN_ID) is held by another test run "
                           f"({_holder(folder, wanted)}); unset MCSPS_TEST_DOMAIN_ID to get a free one")
    raise NoFreeDomain(f"no free ROS domain id in {ids.start}..{ids.stop - 1}: every lock in {folder} is held "
                       f"by another test run; wait for one to end")
