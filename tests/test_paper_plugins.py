"""The paper's three plants as plug-in specs (mcsps_ros.core.paper_plants) against the built-in problems.

Each spec run through the generic plug-in path (PluginProblem and the kernels of plugin_rollout) gives the
built-in problem's episodes bit for bit: in lanes, one episode at a time, recorded, in the plain-Python
replay and in the controller's command, on rows that reach both kinds of episode end (the acrobot: rows
that enter its LQR region); and a short swarm search gives the same history. The problems are built once
per module (the generic kernels' compilation dominates the file's CPU time).
"""

import dataclasses
import math

import numpy as np
import pytest

from mcsps_ros.core import paper_plants, plants, plugins
from mcsps_ros.core.plugins import LQRRegion, PluginError, PluginProblem, check_plant
from mcsps_ros.core.problems import AcrobotProblem, MountainCarProblem, PendulumProblem, make_problem
from mcsps_ros.core.search import MonteCarloSwarmPolicySearch

NAMES = ("pendulum", "mountain_car", "acrobot")
KEY = 99
# Rows of uniform(-300, 300, (1000, 257)), seed 0, that swing the acrobot into its goal box (tests/test_acrobot_lanes.py).
ACRO_GOAL_ROWS = [165, 336, 872]


def pendulum_rows():
    """Two hand-made balancing rows (push towards the side the pole leans to and moves to: score g_theta on
    the features of the theta centre +-pi/4 and g_dot on those of the theta_dot centre +-1, for the actions
    +-1) that balance some episodes for all 3000 steps and drop others, and a random row that falls at once."""
    rows = np.zeros((3, 30))
    for row, (g_theta, g_dot) in zip(rows, ((40.0, 20.0), (40.0, 5.0))):
        row[1:10][[0, 1, 2]] += g_theta  # action -1 (row's first block): theta centre -pi/4 (j = 0, 1, 2)
        row[1:10][[0, 3, 6]] += g_dot    # and theta_dot centre -1 (j = 0, 3, 6)
        row[21:30][[6, 7, 8]] += g_theta  # action +1: theta centre +pi/4 and theta_dot centre +1
        row[21:30][[2, 5, 8]] += g_dot
    rows[2] = np.random.default_rng(7).uniform(-30.0, 30.0, 30)
    return rows


def mountain_car_rows():
    """A row that pushes with the velocity (reaches the goal: test_plugins.py's) and a random one (times out)."""
    rows = np.random.default_rng(5).uniform(-30.0, 30.0, (2, 30))
    rows[0] = 0.0
    rows[0, 1:10][[0, 3, 6]] = 40.0
    rows[0, 21:30][[2, 5, 8]] = 40.0
    return rows


def acrobot_rows():
    """The three goal-reaching rows of seed 0 and six random rows of seed 1 (which never reach the goal box)."""
    goal = np.random.default_rng(0).uniform(-300.0, 300.0, (1000, 257))[ACRO_GOAL_ROWS]
    return np.vstack([goal, np.random.default_rng(1).uniform(-300.0, 300.0, (6, 257))])


ROWS = {"pendulum": pendulum_rows, "mountain_car": mountain_car_rows, "acrobot": acrobot_rows}


@pytest.fixture(scope="module")
def problems():
    """``{name: (built-in problem, the spec's PluginProblem)}``."""
    return {name: (make_problem(name), PluginProblem(name)) for name in NAMES}


def _episodes(name, n_rows):
    # The acrobot is deterministic: one episode per row (9 rows: the lanes of both routes).
    return np.zeros((n_rows, 1), dtype=np.int64) if name == "acrobot" else np.arange(8 * n_rows).reshape(n_rows, 8)


@pytest.fixture(scope="module")
def runs(problems):
    """Per name: rows, episodes, the built-in's rollout and the generic lanes' (both computed once)."""
    out = {}
    for name in NAMES:
        builtin, generic = problems[name]
        rows = ROWS[name]()
        episodes = _episodes(name, rows.shape[0])
        out[name] = (rows, episodes, builtin.rollout(rows, episodes, KEY), generic.rollout(rows, episodes, KEY))
    return out


# -- the registry -----------------------------------------------------------------------------------------
def test_the_built_ins_are_specs_and_make_problem_is_unchanged():
    for name, cls in zip(NAMES, (PendulumProblem, MountainCarProblem, AcrobotProblem)):
        spec = plugins.find_plant(name)
        assert spec is paper_plants.PLANTS[name] and spec.name == name
        assert check_plant(spec) is spec
        assert type(make_problem(name)) is cls  # the specialised kernels stay the route of make_problem
        assert plugins.protocol(name) == tuple(spec.settings()[k] for k in plugins.PROTOCOL_KEYS)
    assert set(NAMES) <= set(plugins.benchmark_names())
    assert not set(NAMES) & set(plugins.plugin_names())
    # A copy of a built-in's spec is a user's plant: under the built-in's name it is refused.
    with pytest.raises(PluginError, match=r"^plug-in 'pendulum': the name is a built-in benchmark's"):
        plugins.register_plant(dataclasses.replace(paper_plants.PENDULUM, max_steps=10))


def test_the_specs_have_the_built_in_problems_settings(problems):
    for name in NAMES:
        builtin, generic = problems[name]
        assert generic.n_parameters == builtin.n_parameters
        assert generic.bounds == tuple(builtin.bounds)
        assert (generic.max_steps, generic.noisy) == (builtin.max_steps, builtin.noisy)
        assert generic.selection_tolerance == builtin.selection_tolerance
        assert generic.max_fitness == builtin.max_fitness
        assert generic.plant.state_names == builtin.plant.state_names
        assert generic.plant.dt == builtin.plant.dt
    assert problems["acrobot"][1].n_parameters == 257


# -- the same bits --------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", NAMES)
def test_lanes_and_one_episode_at_a_time_give_the_built_in_bits(name, problems, runs):
    builtin, generic = problems[name]
    rows, episodes, theirs, mine = runs[name]
    assert episodes.size >= plugins.LANE_MIN_EPISODES  # the generic lane kernel ran
    assert np.array_equal(mine.totals, theirs.totals) and np.array_equal(mine.steps, theirs.steps)
    totals, steps = generic.run_scalar(rows, episodes, KEY)
    assert np.array_equal(totals, theirs.totals) and np.array_equal(steps, theirs.steps)
    np.testing.assert_array_equal(generic.fitness(mine), builtin.fitness(theirs))
    np.testing.assert_array_equal(generic.metric(mine), builtin.metric(theirs))
    # Both kinds of episode end are compared.
    if name == "acrobot":
        assert (theirs.totals[:3] > 0).all() and (theirs.totals[3:] == 0).all()  # the LQR region entered, and not
    else:
        assert (theirs.steps < builtin.max_steps).any() and (theirs.steps == builtin.max_steps).any()


@pytest.mark.parametrize("name", NAMES)
def test_recorded_replayed_and_commanded_give_the_built_in_bits(name, problems):
    builtin, generic = problems[name]
    row = ROWS[name]()[:1]  # a row that balances, reaches the goal, or enters the LQR region
    episodes = np.array([[3]]) if name != "acrobot" else np.zeros((1, 1), dtype=np.int64)
    theirs = builtin.rollout(row, episodes, KEY, record=True)
    mine = generic.rollout(row, episodes, KEY, record=True)
    for field in ("totals", "steps", "states", "commands", "rewards"):
        assert np.array_equal(getattr(mine, field), getattr(theirs, field)), field
    n = int(theirs.steps[0, 0])
    states, commands = theirs.states[0, 0, :n + 1], theirs.commands[0, 0, :n]
    # The plain-Python replay (.py_func of the policy, the spec's functions and plants.py's).
    ref_states, ref_commands, ref_rewards = generic.reference_episode(row, KEY, int(episodes[0, 0]))
    assert np.array_equal(ref_states, states) and np.array_equal(ref_commands, commands)
    assert np.array_equal(ref_rewards, theirs.rewards[0, 0, :n])
    # The controller's command, state by state (every 7th step, and all in the LQR region).
    ep = int(episodes[0, 0])
    picked = [t for t in range(n) if t % 7 == 0 or (name == "acrobot" and plants.acrobot_in_goal(*states[t]))]
    for t in picked:
        assert generic.command(row[0], states[t], KEY, ep, t) == builtin.command(row[0], states[t], KEY, ep, t)
        assert generic.command(row[0], states[t], KEY, ep, t) == commands[t]
    if name == "acrobot":
        in_goal = [t for t in picked if plants.acrobot_in_goal(*states[t])]
        assert in_goal  # the LQR branch of the command was compared
        gain = builtin.policy.gain
        t = in_goal[0]
        assert commands[t] == plants_lqr(states[t], gain)
    else:
        assert n > 100


def plants_lqr(state, gain):
    """The acrobot's LQR torque (policies.acrobot_lqr_torque) in plain Python."""
    from mcsps_ros.core.policies import acrobot_lqr_torque

    return acrobot_lqr_torque.py_func(*state, *gain)


def test_a_spec_object_runs_unregistered(problems, runs):
    # PluginProblem takes a Plant as well as a name: a renamed copy of the acrobot (not registered) gives the
    # same bits, on the kernels already compiled for the spec's functions.
    copy = dataclasses.replace(paper_plants.ACROBOT, name="acrobot_copy")
    problem = PluginProblem(copy)
    assert problem.name == "acrobot_copy" and plugins.find_plant("acrobot_copy") is None
    rows, episodes, theirs, _ = runs["acrobot"]
    assert np.array_equal(problem.rollout(rows, episodes, KEY).totals, theirs.totals)


# -- the same search ------------------------------------------------------------------------------------
def _without_seconds(state):
    return {**state, "history": [{k: v for k, v in r.items() if k != "seconds"} for r in state["history"]]}


@pytest.mark.parametrize("name, trajectories, retest", [("pendulum", 1, 8), ("mountain_car", 3, 8), ("acrobot", 1, 1)])
def test_a_short_swarm_search_has_the_built_in_history(name, trajectories, retest, problems):
    # Three sweeps of 8 particles (the acrobot's built-in prunes hopeless episodes: the same history), then
    # the final selection (the pendulum's selection tolerance and best fitness, the car's tolerance).
    histories = []
    for problem in problems[name]:
        search = MonteCarloSwarmPolicySearch(problem, seed=4, trajectories=trajectories, retest_trajectories=retest,
                                             size=8)
        search.run(3)
        selection = search.final_selection(trajectories=4, confirm_trajectories=4)
        histories.append((_without_seconds(search.state()), selection, search.selection_trajectories_used))
    (mine, mine_sel, mine_used), (theirs, theirs_sel, theirs_used) = histories[1], histories[0]
    assert mine == theirs
    assert len(mine["history"]) == 4 and mine["evaluator"]["trajectories_used"] > 0
    assert (mine_sel.index, mine_sel.estimate, mine_sel.fitness, mine_sel.metric) == \
        (theirs_sel.index, theirs_sel.estimate, theirs_sel.fitness, theirs_sel.metric)
    assert np.array_equal(mine_sel.position, theirs_sel.position) and mine_used == theirs_used


# -- the LQR region's and the new RBF fields' checks ------------------------------------------------------
def _acrobot_with(**policy_changes):
    policy = dataclasses.replace(paper_plants.ACROBOT.policy, **policy_changes)
    return dataclasses.replace(paper_plants.ACROBOT, name="bad", policy=policy)


LQR = paper_plants.ACROBOT.policy.lqr
BAD = [
    (dict(lqr=dataclasses.replace(LQR, gain=(1.0, 2.0, 3.0))),
     "plug-in 'bad': policy lqr gain has 3 entries, state_names has 4"),
    (dict(lqr=dataclasses.replace(LQR, target=(math.nan, 0.0, 0.0, 0.0))),
     "plug-in 'bad': policy lqr target must be finite, got (nan, 0.0, 0.0, 0.0)"),
    (dict(lqr=dataclasses.replace(LQR, high=(1.0, math.inf, 1.0, 1.0))),
     "plug-in 'bad': policy lqr high must be finite, got (1.0, inf, 1.0, 1.0)"),
    (dict(lqr=dataclasses.replace(LQR, low=(0.0, 1.0, 0.0, 0.0), high=(1.0, 0.5, 1.0, 1.0))),
     "plug-in 'bad': policy lqr low must be at most high; not for 'theta2'"),
    (dict(lqr=dataclasses.replace(LQR, gain=None)),
     "plug-in 'bad': policy lqr gain must be a sequence of numbers, got None"),
    (dict(lqr={"gain": (1.0,) * 4}), "plug-in 'bad': policy lqr must be an LQRRegion or None, got dict"),
    (dict(periodic=(0, 1), scaled=True),
     "plug-in 'bad': periodic dimensions need scaled=False (the features see the angle itself, in rad)"),
    (dict(periodic=(0, 4)), "plug-in 'bad': policy periodic must hold distinct state indices 0..3, got (0, 4)"),
    (dict(centres=((0.0,), (0.0,))), "plug-in 'bad': policy centres has 2 entries, state_names has 4"),
    (dict(centres=((0.0,), (), (0.0,), (0.0,))),
     "plug-in 'bad': policy centres for 'theta2' must be a non-empty sequence of finite numbers, got ()"),
    (dict(sigma=(0.25, 0.25, -1.0, 2.25)),
     "plug-in 'bad': sigma must be a positive number or 4 of them (one per state component), "
     "got (0.25, 0.25, -1.0, 2.25)"),
]


@pytest.mark.parametrize("changes, message", BAD)
def test_bad_rbf_and_lqr_fields_get_one_line(changes, message):
    with pytest.raises(PluginError) as info:
        check_plant(_acrobot_with(**changes))
    assert str(info.value) == message and "\n" not in message


@pytest.mark.parametrize("changes, message", [
    (dict(fitness="mean"), "plug-in 'bad': unknown fitness 'mean'; choose one of ('return', 'return_per_step')"),
    (dict(selection_tolerance=-1.0), "plug-in 'bad': selection_tolerance must be a finite number >= 0, got -1.0"),
    (dict(max_fitness=math.nan), "plug-in 'bad': max_fitness must be a finite number or None, got nan"),
])
def test_bad_fitness_fields_get_one_line(changes, message):
    with pytest.raises(PluginError) as info:
        check_plant(dataclasses.replace(paper_plants.PENDULUM, name="bad", **changes))
    assert str(info.value) == message


def test_an_lqr_region_in_a_user_plant_is_checked_and_valid():
    # The acrobot's region on a renamed copy passes the check; one of the wrong length does not (any family
    # field reaches the check through the same spec).
    assert check_plant(_acrobot_with()).name == "bad"
    region = LQRRegion(gain=(1.0, 2.0), target=(0.0, 0.0), low=(-1.0, -1.0), high=(1.0, 1.0))
    with pytest.raises(PluginError, match=r"^plug-in 'bad': policy lqr gain has 2 entries, state_names has 4$"):
        check_plant(_acrobot_with(lqr=region))
