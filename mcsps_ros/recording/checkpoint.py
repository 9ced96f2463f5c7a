"""Checkpoints of a search: written atomically between iterations, continued bit for bit.

A checkpoint is one JSON file::

    {"format": "mcsps_ros.checkpoint", "version": 1, "iteration": K,
     "configuration": {...},   # MonteCarloSwarmPolicySearch.configuration(): must match to continue
     "state": {...}}           # MonteCarloSwarmPolicySearch.state(): swarm, evaluator counters, history

JSON, not pickle: reading a file must never decide what code runs. Floats are
written with ``repr`` (the shortest text that reads back to the same double),
so every float round-trips exactly; NaN and infinities are refused (a state
between iterations has none). The numpy generator state is its
``bit_generator.state``, a dict of (128-bit) ints, which JSON keeps exact.

Written atomically (:mod:`mcsps_ros.files`): the text goes to a temporary
file in the same folder, which is flushed and fsync'ed, then ``os.replace``\\ d
over the checkpoint (and the folder fsync'ed), so the path always holds a
whole checkpoint, the old one or the new one, whenever the writer is killed.
A kill can leave a ``.<name>.*.part`` file beside it; it is never read.
"""

import json
import os

from ..core.search import record_dict
from ..files import write_bytes

FORMAT = "mcsps_ros.checkpoint"
VERSION = 2


class CheckpointError(ValueError):
    """A checkpoint file that cannot be read or continued; the message names the file."""


class CheckpointMismatch(CheckpointError):
    """A checkpoint of another configuration; ``fields`` lists ``(name, in the file, here)``."""

    def __init__(self, path, fields):
        self.path, self.fields = path, fields
        diffs = "; ".join(f"{name} = {json.dumps(saved)} in the checkpoint, {json.dumps(now)} here"
                          for name, saved, now in fields)
        super().__init__(f"checkpoint {path} was written by a run of another configuration: {diffs}. Start "
                         f"with the checkpoint's configuration, or use another checkpoint path")


def _refuse_constant(name):
    raise ValueError(f"{name} is not a finite number")


def write(path, document):
    """Write ``document`` (JSON-able) to ``path`` atomically (:func:`mcsps_ros.files.write_bytes`)."""
    write_bytes(path, json.dumps(document, allow_nan=False, separators=(",", ":")).encode("utf-8"))


def save(path, search):
    """Write a checkpoint of ``search`` (between iterations) to ``path``."""
    write(path, document(search, search.state()))


def document(search, state):
    return {"format": FORMAT, "version": VERSION, "iteration": state["swarm"]["iteration"],
            "configuration": search.configuration(), "state": state}


def read(path):
    """The checkpoint document at ``path``; :class:`CheckpointError` if it is not a readable checkpoint."""
    try:
        with open(path, "rb") as f:
            doc = json.loads(f.read().decode("utf-8"), parse_constant=_refuse_constant)
    except OSError as exc:
        raise CheckpointError(f"cannot read checkpoint {path}: {exc.strerror}") from None
    except ValueError as exc:  # JSON and UTF-8 errors
        raise CheckpointError(f"{path} is not a checkpoint (not whole JSON: {exc})") from None
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise CheckpointError(f"{path} is not an mcsps_ros checkpoint (no \"format\": \"{FORMAT}\")")
    if doc.get("version") != VERSION:
        raise CheckpointError(f"checkpoint {path} has format version {doc.get('version')!r}; this mcsps_ros "
                              f"reads version {VERSION}")
    if not isinstance(doc.get("configuration"), dict) or not isinstance(doc.get("state"), dict):
        raise CheckpointError(f"checkpoint {path} lacks its configuration or state")
    return doc


def differences(saved, now):
    """``[(field, saved value, current value)]`` of two configurations (compared as JSON values)."""
    now = json.loads(json.dumps(now))
    return [(k, saved.get(k), now.get(k)) for k in sorted(set(saved) | set(now)) if saved.get(k) != now.get(k)]


def load_into(path, search):
    """Check the checkpoint at ``path`` against ``search``'s configuration and restore it into ``search``.

    Returns the iteration it continues from. :class:`CheckpointMismatch` names the differing fields;
    :class:`CheckpointError` for an unreadable or malformed file (``search`` is then unchanged).
    """
    doc = read(path)
    diffs = differences(doc["configuration"], search.configuration())
    if diffs:
        raise CheckpointMismatch(path, diffs)
    iteration, swarm = doc.get("iteration"), doc["state"].get("swarm")
    if isinstance(iteration, bool) or not isinstance(iteration, int):
        raise CheckpointError(f"checkpoint {path} is malformed: iteration must be an integer, got {iteration!r}")
    at = swarm.get("iteration") if isinstance(swarm, dict) else None  # its own type is checked by restore
    if isinstance(at, int) and not isinstance(at, bool) and at != iteration:
        raise CheckpointError(f"checkpoint {path} is malformed: iteration is {iteration} but state.swarm.iteration "
                              f"is {at}")
    try:
        search.restore(doc["state"])  # checks every field first: a refused state changes nothing
    except (KeyError, TypeError, ValueError, IndexError, AttributeError) as exc:
        raise CheckpointError(f"checkpoint {path} is malformed: {exc}") from None
    return search.swarm.iteration


class Checkpointer:
    """Writes ``search``'s checkpoints to ``path``: every ``every`` iterations, at ``last``, and on :meth:`flush`.

    Call :meth:`after_iteration` after each whole iteration: it keeps an in-memory snapshot (cheap:
    the history is append-only, so only its length is kept), so that :meth:`flush` can write the last
    whole iteration's state even when the run is stopped in the middle of the next one.
    """

    def __init__(self, path, every, search, last=None):
        if int(every) != every or every < 1:
            raise ValueError(f"checkpoint interval must be an integer >= 1, got {every!r}")
        folder = os.path.dirname(os.path.abspath(path))
        if not os.path.isdir(folder):
            raise CheckpointError(f"cannot write checkpoint {path}: the folder {folder} does not exist")
        self.path, self.every, self.search, self.last = path, int(every), search, last
        self.written = search.swarm.iteration if search.swarm.initialised else None
        self._snapshot = None  # (state without history, history length) of the last whole iteration

    def after_iteration(self, record):
        """Snapshot the search as it is after ``record``'s iteration; write it when due. Returns True if written."""
        state = self.search.state(with_history=False)
        self._snapshot = (state, len(self.search.history))
        if record.iteration % self.every == 0 or record.iteration == self.last:
            self._write()
            return True
        return False

    def pending(self):
        """The iteration of a snapshot not yet written, or ``None``."""
        if self._snapshot is None or self._snapshot[0]["swarm"]["iteration"] == self.written:
            return None
        return self._snapshot[0]["swarm"]["iteration"]

    def flush(self):
        """Write the last whole iteration's snapshot if it is newer than the file; returns its iteration or None."""
        iteration = self.pending()
        if iteration is not None:
            self._write()
        return iteration

    def _write(self):
        state, n = self._snapshot
        state = dict(state, history=[record_dict(r) for r in self.search.history[:n]])
        write(self.path, document(self.search, state))
        self.written = state["swarm"]["iteration"]
