"""Runs in lockstep: the rollout requests of many runs served by one kernel call per round.

A run (a swarm search, a policy gradient, a whole ``experiment`` trial)
is written as a request generator: it yields a
:class:`~mcsps_ros.core.search.RolloutRequest` whenever it needs episodes and is
sent their :class:`~mcsps_ros.core.problems.Rollouts` (``search.requests``,
``gradient.requests``, ``experiment.trial_requests``). Alone,
:func:`~mcsps_ros.core.search.drive` serves each request by itself.
:func:`run_lockstep` advances K such runs of one problem together: each
round gathers the request every live run is waiting on into one
:meth:`Problem.rollout` call (rows of all runs, each row with its run's
rollout key), then sends each run its own rows. Runs that return drop out.

Why this gives the same bits as alone: a run's next request depends only on
the rollouts it was sent, an episode depends only on its row's parameters,
key and episode index (never on the batch it runs in, nor on the kernel:
``docs/kernels.md``), and every run numbers its own episodes. What changes is
the batch size: the asynchronous swarm asks for 1-2 episodes at a time, so
alone its training rollouts are tiny calls; K runs in lockstep make calls
of K-2K episodes, which run in the lane kernels.
"""

import numpy as np

from .problems import Rollouts


def _split(rollouts, sizes, shapes):
    # Rows of one combined call back into one Rollouts per request, in its own (P, M) shape.
    out, start = [], 0
    fields = ("totals", "steps", "states", "commands", "applied", "rewards")
    for size, shape in zip(sizes, shapes):
        parts = {}
        for name in fields:
            a = getattr(rollouts, name)
            if a is not None:
                a = a[start:start + size]
                parts[name] = a.reshape(shape + a.shape[2:])
        out.append(Rollouts(**parts))
        start += size
    return out


def serve_together(problem, requests):
    """The rollouts of each of ``requests``, from one ``problem.rollout`` call per recording mode.

    Requests of one mode are stacked into one batch: rows as they are when
    every request has the same M, else one row per episode (the policy row
    repeated M times; an episode is the same in either layout). Each row
    carries its request's rollout key. Returns a list in the order of
    ``requests``; cutoffs are kept with their rows.
    """
    results = [None] * len(requests)
    for record in (False, True):
        chosen = [k for k, r in enumerate(requests) if bool(r.record) == record]
        if not chosen:
            continue
        group = [requests[k] for k in chosen]
        per_row = len({r.episodes.shape[1] for r in group}) == 1
        if per_row:
            params = np.concatenate([r.params for r in group])
            episodes = np.concatenate([r.episodes for r in group])
            sizes = [r.episodes.shape[0] for r in group]
        else:
            params = np.concatenate([np.repeat(r.params, r.episodes.shape[1], axis=0) for r in group])
            episodes = np.concatenate([r.episodes.reshape(-1, 1) for r in group])
            sizes = [r.episodes.size for r in group]
        keys = np.repeat(np.array([r.key for r in group], dtype=np.uint64), sizes)
        cutoffs = None
        if any(r.cutoffs is not None for r in group):
            # -inf (none) for requests without; in the one-row-per-episode layout, repeated with the policy.
            cutoffs = np.concatenate([
                np.repeat(np.full(r.episodes.shape[0], -np.inf) if r.cutoffs is None else r.cutoffs,
                          1 if per_row else r.episodes.shape[1]) for r in group])
        rollouts = problem.rollout(params, episodes, keys, record=record, cutoffs=cutoffs)
        for k, part in zip(chosen, _split(rollouts, sizes, [r.episodes.shape for r in group])):
            results[k] = part
    return results


def run_lockstep(runs, problem):
    """Drive the request generators ``runs`` together on ``problem``; return their values, in order.

    Every round serves the pending request of each live run with
    :func:`serve_together` (one kernel call, two if some requests are recorded
    and some not) and sends each run its rollouts; a run that returns leaves.
    Each run's value is what it returns when driven alone
    (:func:`~mcsps_ros.core.search.drive`), bit for bit.
    """
    values = [None] * len(runs)
    pending = {}  # run index -> the request it waits on
    for k, run in enumerate(runs):
        try:
            pending[k] = next(run)
        except StopIteration as stop:
            values[k] = stop.value
    while pending:
        waiting = list(pending.items())
        for (k, _), rollouts in zip(waiting, serve_together(problem, [r for _, r in waiting])):
            try:
                pending[k] = runs[k].send(rollouts)
            except StopIteration as stop:
                values[k] = stop.value
                del pending[k]
    return values
