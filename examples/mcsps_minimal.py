"""Monte-Carlo Swarm Policy Search on the inverted pendulum, in one file of plain numpy.

The whole method, top to bottom: counter-based random numbers, the pendulum, the Gibbs RBF policy, a
5 x 5 von Neumann swarm with asynchronous updates and re-estimated personal bests, and the re-test of the
swarm's best on a stream of its own. It imports nothing from mcsps_ros, yet for the same seed it gives
the package's engine's history bit for bit (tests/test_minimal_example.py holds it to that).

    python examples/mcsps_minimal.py            # a short demo (see examples/README.md for its time)
    python examples/mcsps_minimal.py --paper    # the paper's run: 200 iterations, re-tests of 500 episodes
"""

import argparse
import math
import sys
import time
from dataclasses import dataclass, fields

import numpy as np


@dataclass
class Args:
    seed: int = 1                   # the run seed: swarm, training episodes and re-tests all derive from it
    iterations: int = 50            # swarm sweeps after the initial one (paper: 200)
    trajectories: int = 1           # M, episodes per fitness estimate, equation (4) (paper: 1)
    retest_trajectories: int = 20   # fresh episodes the swarm's best is re-tested on (paper: 500)
    rows: int = 5                   # the swarm is a rows x cols torus (paper: 5 x 5 = 25 particles)
    cols: int = 5
    bound: float = 100.0            # parameters are drawn in and confined to [-bound, bound]
    max_steps: int = 3000           # episode cap: a policy that balances this long scores 0
    paper: bool = False             # the paper's protocol: sets iterations 200, retest_trajectories 500


INERTIA, ACCELERATION = 0.729844, 1.496180   # Clerc-Kennedy constriction: w and c1 = c2
GRAVITY, POLE_MASS, CART_MASS, POLE_LENGTH = 9.8, 2.0, 8.0, 0.5   # m/s^2, kg, kg, m
ALPHA = 1.0 / (POLE_MASS + CART_MASS)        # 1/kg
DT, FORCE, NOISE = 0.1, 50.0, 0.1            # s; N per unit action; relative actuator noise (+-5 N)
CENTRES = (-math.pi / 4, 0.0, math.pi / 4), (-1.0, 0.0, 1.0)   # RBF grid on (theta rad, theta_dot rad/s)
INV_TWO_SIGMA_SQ = 1.0 / (2.0 * 1.0 ** 2)    # RBF width sigma = 1
N_PARAMETERS = 3 * (1 + 9)                   # per action: a constant and 9 RBF weights
PURPOSE_INIT, PURPOSE_ACTION, PURPOSE_NOISE = 0, 16, 17   # which stream a draw belongs to (+1: theta_dot)
MASK64 = (1 << 64) - 1


def mix64(z):
    """SplitMix64's finaliser: an invertible scramble of a 64-bit integer."""
    z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & MASK64
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & MASK64
    return z ^ (z >> 31)


def uniform(key, episode, step, purpose):
    """A double in [0, 1) that depends on its four counters only: no generator state, so an episode's
    draws are the same whichever batch, order or process it runs in."""
    z = mix64(key ^ ((purpose * 0x9E3779B97F4A7C15) & MASK64))
    z = mix64((z + episode * 0xD1B54A32D192ED03) & MASK64)
    z = mix64((z + step * 0xAEF17502108EF2D9) & MASK64)
    return float(z >> 11) * 2.0 ** -53     # the 53 high bits


def gibbs_action(params, theta, theta_dot, toss):
    """An action in {-1, 0, 1}: softmax of three logits c_i + sum_j a_ij phi_j(s), drawn with ``toss``."""
    rbf = [[math.exp(-(x - c) * (x - c) * INV_TWO_SIGMA_SQ) for c in axis]   # exp(-(x - c)^2 / (2 sigma^2))
           for x, axis in zip((theta, theta_dot), CENTRES)]
    phi = [e0 * e1 for e0 in rbf[0] for e1 in rbf[1]]   # theta's centres outer
    logits = []
    for i in range(3):                      # params: [c_-1, a_-1 (9), c_0, a_0 (9), c_+1, a_+1 (9)]
        logit = params[10 * i]
        for j in range(9):
            logit += params[10 * i + 1 + j] * phi[j]
        logits.append(logit)
    top = max(logits)                       # logits reach hundreds: exp(l - top) keeps the weights finite
    w = [1.0 if logit == top else math.exp(logit - top) for logit in logits]
    t = toss * (w[0] + w[1] + w[2])         # P(a) = w_a / sum(w), compared without dividing
    return -1 if t <= w[0] else 0 if t <= w[0] + w[1] else 1


def pendulum_step(theta, theta_dot, force):
    """One explicit-Euler step of DT under ``force`` (N), both updates from the old state (paper 3.1, with
    sin(2 theta) / 2 written sin theta cos theta). Returns the new (theta rad, theta_dot rad/s)."""
    sin, cos = math.sin(theta), math.cos(theta)
    theta_ddot = ((GRAVITY * sin - ALPHA * POLE_MASS * POLE_LENGTH * sin * cos * theta_dot * theta_dot
                   - ALPHA * cos * force)
                  / (4.0 * POLE_LENGTH / 3.0 - ALPHA * POLE_MASS * POLE_LENGTH * cos * cos))
    return theta + DT * theta_dot, theta_dot + DT * theta_ddot


def initial_state(key, index):
    """The start (theta, theta_dot) of episode ``index``: both ~ U[-0.1, 0.1]."""
    return -0.1 + 0.2 * uniform(key, index, 0, PURPOSE_INIT), -0.1 + 0.2 * uniform(key, index, 0, PURPOSE_INIT + 1)


def run_episode(params, key, index, max_steps):
    """Steps and total reward of pendulum episode ``index``: reward -1 at the fall |theta| >= pi/2, else 0."""
    params = params.tolist()                # Python floats: the same IEEE arithmetic, faster per step
    theta, theta_dot = initial_state(key, index)
    for t in range(max_steps):
        action = gibbs_action(params, theta, theta_dot, uniform(key, index, t, PURPOSE_ACTION))
        force = FORCE * (action + NOISE * (2.0 * uniform(key, index, t, PURPOSE_NOISE) - 1.0))  # noise at a = 0 too
        theta, theta_dot = pendulum_step(theta, theta_dot, force)
        if abs(theta) >= math.pi / 2:
            return t + 1, -1.0
    return max_steps, 0.0


def estimate(params, key, first, m, max_steps):
    """Equation (4) on episodes first..first+m-1: (mean fitness, mean steps). A trajectory's fitness is its
    return per step, -1/T for a fall at step T and 0 for balancing to the cap (the authors' code)."""
    runs = [run_episode(params, key, first + k, max_steps) for k in range(m)]
    steps = np.array([s for s, _ in runs], dtype=np.float64)
    return float(np.mean(np.array([r for _, r in runs]) / steps)), float(np.mean(steps))


def run(args, report=print):
    """Run the search; returns one record per iteration (0: the initial swarm) with the swarm's arrays."""
    S, D, lower, upper, M = args.rows * args.cols, N_PARAMETERS, -args.bound, args.bound, args.trajectories
    # Informants of particle k = cols r + c: itself and its four neighbours on the torus, sorted (ties go low).
    informants = [np.array(sorted({args.cols * r + c, args.cols * ((r - 1) % args.rows) + c,
                                   args.cols * ((r + 1) % args.rows) + c, args.cols * r + (c - 1) % args.cols,
                                   args.cols * r + (c + 1) % args.cols}))
                  for r in range(args.rows) for c in range(args.cols)]
    # One seed, three independent streams: the swarm's draws, the training episodes, the re-test episodes.
    swarm_seq, train_seq, retest_seq = np.random.SeedSequence(args.seed).spawn(3)
    rng = np.random.default_rng(swarm_seq)
    train_key, retest_key = (int(s.generate_state(1, dtype=np.uint64)[0]) >> 1 for s in (train_seq, retest_seq))
    train_episode = retest_episode = 0      # the next unused episode index of each stream

    def train_estimate(x):                  # M fresh training episodes, numbered in the order asked for
        nonlocal train_episode
        fitness, _ = estimate(x, train_key, train_episode, M, args.max_steps)
        train_episode += M
        return fitness

    start = time.perf_counter()
    positions = rng.uniform(lower, upper, (S, D))   # uniform in the box, at rest, each scored once
    velocities = np.zeros((S, D))
    best_positions = positions.copy()
    best_fitness = np.array([train_estimate(x) for x in positions])
    estimates = best_fitness.tolist()       # every fitness estimate of the iteration, in order
    retested = None                         # (position, metric) of the last re-test, reused while unchanged
    history = []
    for iteration in range(args.iterations + 1):
        for i in range(S if iteration > 0 else 0):   # asynchronous: each move sees the estimates before it
            local = informants[i][np.argmax(best_fitness[informants[i]])]   # read now, not at sweep start
            r1, r2 = rng.random(D), rng.random(D)
            x = positions[i]                # a view: the updates below move particle i in place
            velocities[i] = (INERTIA * velocities[i] + ACCELERATION * r1 * (best_positions[i] - x)
                             + ACCELERATION * r2 * (best_positions[local] - x))     # equation (5)
            x += velocities[i]
            outside = (x < lower) | (x > upper)             # confinement: to the bound, at rest
            x[:] = np.clip(x, lower, upper)
            velocities[i][outside] = 0.0
            new = train_estimate(x)
            # The personal best is re-estimated on fresh episodes every time it competes (noisy problem).
            best_fitness[i] = train_estimate(best_positions[i])
            estimates += [new, best_fitness[i]]
            if new > best_fitness[i]:
                best_positions[i], best_fitness[i] = x, new
        best = int(np.argmax(best_fitness))
        if retested is None or not np.array_equal(retested[0], best_positions[best]):   # for reporting only
            _, metric = estimate(best_positions[best], retest_key, retest_episode, args.retest_trajectories,
                                 args.max_steps)
            retest_episode += args.retest_trajectories
            retested = (best_positions[best].copy(), metric)
        history.append(dict(iteration=iteration, best_index=best, best_estimate=float(best_fitness[best]),
                            best_metric=retested[1], trajectories_used=train_episode, estimates=estimates,
                            positions=positions.copy(), velocities=velocities.copy(),
                            best_positions=best_positions.copy(), best_fitness=best_fitness.copy()))
        report(f"iteration {iteration:3d}  best particle {best:2d}  estimate {best_fitness[best]:+.6f}  "
               f"re-test {retested[1]:6.1f} steps  trajectories {train_episode:5d}  "
               f"({time.perf_counter() - start:.1f} s)")
        start, estimates = time.perf_counter(), []
    return history


def parse_args(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    for f in fields(Args):
        flag = "--" + f.name.replace("_", "-")
        if f.type is bool:
            parser.add_argument(flag, action="store_true", help="see the Args block at the top of the file")
        else:
            parser.add_argument(flag, type=f.type, default=f.default, help="default: %(default)s")
    args = Args(**vars(parser.parse_args(argv)))
    if args.paper:
        args.iterations, args.retest_trajectories = 200, 500
    for name, least in (("iterations", 0), ("trajectories", 1), ("retest_trajectories", 1), ("rows", 1),
                        ("cols", 1), ("max_steps", 1)):
        if getattr(args, name) < least:
            parser.error(f"--{name.replace('_', '-')} must be >= {least}, got {getattr(args, name)}")
    if not 0 < args.bound < math.inf:
        parser.error(f"--bound must be positive and finite, got {args.bound}")
    return args


if __name__ == "__main__":
    arguments = parse_args()
    try:
        print(f"MCSPS on the pendulum: {arguments}", flush=True)
        run(arguments, report=lambda line: print(line, flush=True))   # each line as it comes, through pipes too
    except KeyboardInterrupt:
        sys.exit(130)
