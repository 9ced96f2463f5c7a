"""The ros evaluator's episode state machine (EpisodeRun) on its own: when it restarts, driven by hand-made events."""

from mcsps_ros.nodes import ros_evaluator
from mcsps_ros.nodes.ros_evaluator import RESTART_AFTER, EpisodeRun


def started_run():
    resets = []
    run = EpisodeRun(key=7, episode=3, first_request=1, send_reset=lambda *a: resets.append(a), timeout=60.0, now=0.0)
    run.on_event({"event": "start", "key": 7, "episode": 3, "request": 1}, 0.0)
    run.on_state((7, 3, 5, True), 0.5)   # the final state, at step 5
    run.on_event({"event": "end", "key": 7, "episode": 3, "request": 1, "steps": 5, "return": -5.0}, 0.5)
    return run, resets


def test_rewards_an_end_event_still_waits_for_hold_off_the_restart():
    run, resets = started_run()
    t = 0.5
    for received in range(1, 6):         # the rewards lag: each comes a little under RESTART_AFTER later
        t += 0.9 * RESTART_AFTER
        run.on_reward(received, t)
        assert run.tick(t) is False
    assert (run.request, run.restarts, len(resets)) == (1, 0, 1)


def test_rewards_past_every_candidates_steps_are_no_progress():
    run, resets = started_run()
    t = 0.5
    for received in range(6, 12):        # more rewards than the end event has steps: a flood, not a lag
        t += 0.4 * RESTART_AFTER
        run.on_reward(received, t)
    run.tick(t)
    assert (run.request, run.restarts, len(resets)) == (2, 1, 2)
    assert resets[-1] == (7, 3, 2)


def test_without_a_pending_end_event_a_reward_is_no_progress():
    resets = []
    run = EpisodeRun(key=7, episode=3, first_request=1, send_reset=lambda *a: resets.append(a), timeout=60.0, now=0.0)
    run.on_event({"event": "start", "key": 7, "episode": 3, "request": 1}, 0.0)
    run.on_reward(1, 0.9 * RESTART_AFTER)
    run.tick(1.5 * RESTART_AFTER)
    assert run.restarts == 1 and ros_evaluator.EpisodeRun.RUNNING != run.phase
