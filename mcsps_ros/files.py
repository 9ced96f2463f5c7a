"""Writing files so that a file under its final name is always whole.

Every file the package writes under a final name (MCAP recordings, results
files, ``summary.md``, checkpoints, figures, benchmark outputs) goes through
:class:`AtomicFile`:

1. the data goes to a temporary file of a unique name in the same folder,
   ``.<name>.<random>.part`` (:func:`tempfile.mkstemp`): two writers of one
   path never share a temporary, and the rename below never crosses a file
   system;
2. :meth:`AtomicFile.commit` flushes it, ``os.fsync``\\ s it (its bytes are
   on disk before its name is), ``os.replace``\\ s it onto the final name (one
   rename: a reader sees the old file or the new one, never a mix) and
   ``os.fsync``\\ s the folder (the rename itself survives a power loss);
3. on any exception (``KeyboardInterrupt`` and ``SystemExit`` included)
   :meth:`AtomicFile.discard` closes and removes the temporary: the final
   name keeps whatever it held before.

A process killed outright (SIGKILL, power loss) can leave its temporary
behind; nothing ever reads a ``.part`` file, and :func:`leftovers` lists them.
Of two writers of one path, the one that commits last wins, whole.

:func:`append_line` is the other way the package writes: one whole line
appended to a file opened with ``O_APPEND`` (the results file's trial lines),
in one ``os.write`` where the kernel allows, then ``fsync``.

No numpy, no ROS: scripts and benchmarks use it too.
"""

import contextlib
import os
import tempfile

SUFFIX = ".part"
_UMASK = os.umask(0o022)
os.umask(_UMASK)  # read once, at import: os.umask can only be read by setting it


def temporary_prefix(path):
    """The prefix of ``path``'s temporaries: ``.<name>.`` (hidden, and naming the file they become)."""
    return f".{os.path.basename(os.fspath(path))}."


def leftovers(path):
    """Temporaries of ``path`` left in its folder (by writers killed before they committed), sorted."""
    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    prefix = temporary_prefix(path)
    try:
        names = os.listdir(folder)
    except OSError:
        return []
    return sorted(os.path.join(folder, n) for n in names if n.startswith(prefix) and n.endswith(SUFFIX))


def fsync_folder(folder):
    """``os.fsync`` a folder, so that a rename in it is on disk; file systems that cannot are skipped."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass  # e.g. EINVAL on some network file systems: the file itself is whole either way
    finally:
        os.close(fd)


class AtomicFile:
    """A file written under a temporary name beside ``path`` and moved onto ``path`` by :meth:`commit`.

    ``mode``: ``"wb"`` (binary) or ``"w"`` (text, ``encoding`` default UTF-8, ``newline`` as for
    :func:`open`). ``file`` is the open file object to write to. The folder must exist. The file gets
    the permissions an ordinary :func:`open` would give it (0666 less the umask), not mkstemp's 0600.
    Use :func:`atomic_write` for a ``with`` block; keep the object for a writer that stays open (the
    MCAP recorder) and call :meth:`commit` or :meth:`discard` exactly once.
    """

    def __init__(self, path, mode="wb", encoding=None, newline=None):
        if mode not in ("wb", "w"):
            raise ValueError(f"AtomicFile mode must be 'wb' or 'w', got {mode!r}")
        self.path = os.fspath(path)
        self.folder = os.path.dirname(os.path.abspath(self.path))
        self.committed = False
        self.closed = False
        self.file = None
        fd, self.temporary = tempfile.mkstemp(dir=self.folder, prefix=temporary_prefix(self.path), suffix=SUFFIX)
        try:
            os.fchmod(fd, 0o666 & ~_UMASK)
            if mode == "wb":
                self.file = os.fdopen(fd, "wb")
            else:
                self.file = os.fdopen(fd, "w", encoding=encoding or "utf-8", newline=newline)
        except BaseException:
            if self.file is None:
                os.close(fd)
            self._remove()
            raise

    def write(self, data):
        return self.file.write(data)

    def fileno(self):
        return self.file.fileno()

    def commit(self):
        """Flush, fsync, rename onto the final name, fsync the folder. On failure the temporary is removed."""
        if self.closed:
            raise ValueError(f"{self.path}: this atomic write is already {'committed' if self.committed else 'discarded'}")
        try:
            self.file.flush()
            os.fsync(self.file.fileno())
            self.file.close()
            os.replace(self.temporary, self.path)
        except BaseException:
            self.discard()
            raise
        self.closed = self.committed = True
        fsync_folder(self.folder)
        return self.path

    def discard(self):
        """Close and remove the temporary (the final name is left as it was); idempotent.

        Returns the temporary's path if it could not be removed, else ``None``.
        """
        if self.committed:
            return None
        self.closed = True
        try:
            self.file.close()
        except OSError:
            pass  # a failed flush of data that is thrown away anyway
        return self._remove()

    def _remove(self):
        try:
            os.unlink(self.temporary)
        except FileNotFoundError:
            pass
        except OSError:
            return self.temporary
        return None


@contextlib.contextmanager
def atomic_write(path, mode="w", encoding=None, newline=None):
    """``with atomic_write(path) as f: f.write(...)``: ``path`` gets the whole text (``"w"``) or bytes
    (``"wb"``) when the block ends, and is untouched if the block raises (the temporary is removed)."""
    target = AtomicFile(path, mode, encoding, newline)
    try:
        yield target.file
    except BaseException:
        target.discard()
        raise
    target.commit()


def write_bytes(path, data):
    """Write ``data`` (bytes) to ``path`` atomically; returns ``path``."""
    with atomic_write(path, "wb") as f:
        f.write(data)
    return path


def write_text(path, text, encoding="utf-8"):
    """Write ``text`` to ``path`` atomically; returns ``path``."""
    with atomic_write(path, "w", encoding=encoding) as f:
        f.write(text)
    return path


def save_figure(fig, path, **savefig_options):
    """``fig.savefig`` into ``path`` atomically (format from the file name's suffix, e.g. ``.png``)."""
    fmt = os.path.splitext(os.fspath(path))[1].lstrip(".").lower() or None
    with atomic_write(path, "wb") as f:
        fig.savefig(f, format=fmt, **savefig_options)
    return path


def open_append(path):
    """A file descriptor of ``path`` (which must exist) for :func:`append_line`: write-only, ``O_APPEND``."""
    return os.open(os.fspath(path), os.O_WRONLY | os.O_APPEND | getattr(os, "O_CLOEXEC", 0))


def append_line(fd, line):
    """Append ``line`` (text without its newline) and ``"\\n"`` to ``fd`` (from :func:`open_append`), then fsync.

    The line goes out in one ``os.write`` (a regular file takes it whole unless the disk is full or the
    process is killed outright; then the rest is written by the same call, never interleaved with another
    line), so a signal handled in Python can only come before or after it: the file holds whole lines.
    """
    data = (line + "\n").encode("utf-8")
    view = memoryview(data)
    while view:
        written = os.write(fd, view)
        view = view[written:]
    os.fsync(fd)
