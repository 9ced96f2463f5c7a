"""A peer that forges the live episode's end event cannot change a ros-evaluator training.

Key, episode and request numbers of the episode in progress are public: the
evaluator sends them on ``reset`` and the simulator echoes them in its start
event. This test's node reads them there and, the moment an episode starts,
publishes an end event for exactly that episode with a wrong step count and
return, well before the simulator's true end. The evaluator must drop every
such event with a warning (its own view of the episode, the final state and
the rewards it received, does not confirm it), wait for the true end, and
train exactly as the batch evaluator does for the same seed: every progress
message equal to its history, bit for bit.
"""

import json

import numpy as np
from std_msgs.msg import Float64MultiArray, String, UInt64MultiArray

from mcsps_ros import topics
from mcsps_ros.core.problems import make_problem
from mcsps_ros.core.search import MonteCarloSwarmPolicySearch
from mcsps_ros.nodes.common import PROGRESS_QOS, STREAM_QOS
from ros_helpers import Probe, output, start_node, stop, unique_namespace

TIMEOUT = 120.0  # s: a bound on each wait only (a loaded 2-core machine runs every node slowly)
FORGERY_SEED = 2207  # the forged step counts and returns
ITERATIONS = 3       # progress messages to see after the first dropped forgery
RUN = {"seed": 5, "iterations": 100000, "swarm.size": 4, "trajectories": 1, "retest_trajectories": 5,
       "log_every": 1, "evaluator": "ros", "bag_path": "none", "episode_timeout": 60.0}
DROPPED = "is not the episode's result"


def test_a_forged_end_event_of_the_live_episode_is_dropped_and_the_history_is_unchanged(ros, tmp_path):
    ns = unique_namespace()
    problem = make_problem("pendulum")
    procs = [start_node("simulator", ns, "-p", "mode:=lockstep", log_dir=str(tmp_path)),
             start_node("controller", ns, log_dir=str(tmp_path)),
             start_node("optimizer", ns, *[a for k, v in RUN.items() for a in ("-p", f"{k}:={v}")],
                        log_dir=str(tmp_path))]
    optimizer = procs[2]
    probe = Probe(ros, ns, {topics.PROGRESS: Float64MultiArray}, qos=PROGRESS_QOS)
    progress = probe.messages[topics.PROGRESS]
    node = probe.node
    forger = f"{ns}/{node.get_name()}"
    rng = np.random.default_rng(FORGERY_SEED)
    resets = {}    # request -> (key, episode), as the evaluator sent it
    forged = {}    # request -> the forged end event
    end_pub = node.create_publisher(String, topics.EPISODE, STREAM_QOS)
    # The session's executor may still hold events of this node's subscriptions after it is destroyed: the
    # forger must not publish then, through a publisher that is gone (a failure in whichever test spins next).
    closed = []

    def on_reset(msg):
        data = [int(v) for v in msg.data]
        if len(data) == 3:
            resets[data[2]] = (data[0], data[1])

    def on_episode(msg):
        event = json.loads(msg.data)
        request = event.get("request")
        # The simulator's start of a reset we saw: the episode is live, its true end some steps away.
        if closed or event.get("event") != "start" or request not in resets or request in forged:
            return
        key, episode = resets[request]
        lie = {"event": "end", "benchmark": "pendulum", "mode": "lockstep", "key": key, "episode": episode,
               "request": request, "steps": int(rng.integers(1, problem.max_steps + 1)),
               "return": float(rng.uniform(-3.0, 0.0)), "terminated": True, "commands_dropped": 0}
        end_pub.publish(String(data=json.dumps(lie)))
        forged[request] = lie

    node.create_subscription(UInt64MultiArray, topics.RESET, on_reset, STREAM_QOS)
    node.create_subscription(String, topics.EPISODE, on_episode, STREAM_QOS)

    def alive():
        return all(p.poll() is None for p in procs)

    def dropped():
        return DROPPED in output(optimizer)[1]

    try:
        assert probe.wait(lambda: (forged and dropped()) or not alive(), TIMEOUT), \
            (f"forgery seed {FORGERY_SEED}", len(forged), [output(p) for p in procs])
        assert alive(), [output(p) for p in procs]
        # Training goes on with forgeries at every episode: wait for more iterations.
        seen = len(progress)
        assert probe.wait(lambda: len(progress) >= seen + ITERATIONS or not alive(), TIMEOUT), \
            [output(p) for p in procs]
        assert alive(), [output(p) for p in procs]
    finally:
        closed.append(True)
        probe.close()
        codes = stop(*reversed(procs))
    texts = {p.node_name: "".join(output(p)) for p in procs}
    for name, text in texts.items():
        assert "Traceback" not in text, (name, text)
    assert codes[1:] == [0, 0] and codes[0] in (0, 130), (codes, texts)

    # The warning says what was dropped and why, and names the topic's publishers (this test's node among them).
    lines = [line for line in texts["optimizer"].splitlines() if DROPPED in line]
    assert lines and all(f"on {ns}/episode: end event of episode " in line for line in lines), lines
    assert any("confirm another end event" in line for line in lines), lines
    assert all(f"{ns}/simulator" in line and forger in line for line in lines), lines
    assert any(f"says {lie['steps']} steps, return {lie['return']!r}" in lines[0] for lie in forged.values()), \
        (lines[0], f"forgery seed {FORGERY_SEED}")

    # Every progress message equals the batch evaluator's history for the same seed, bit for bit.
    search = MonteCarloSwarmPolicySearch(problem, seed=RUN["seed"], trajectories=RUN["trajectories"],
                                         retest_trajectories=RUN["retest_trajectories"], size=RUN["swarm.size"])
    history = search.run(int(progress[-1].data[0]))
    assert [int(m.data[0]) for m in progress] == list(range(len(history)))
    for msg in progress:
        iteration, estimate, metric, used, _ = msg.data
        record = history[int(iteration)]
        assert (record.iteration, record.best_estimate, record.best_metric, record.trajectories_used) == (
            iteration, estimate, metric, used), f"forgery seed {FORGERY_SEED}"
