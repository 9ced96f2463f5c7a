"""Single steps of the three plants against values worked out by hand from the equations."""

import math

import numpy as np
import pytest

import plant_equations as eq
from mcsps_ros.core import plants
from mcsps_ros.core.rng import PURPOSE_INIT, PURPOSE_NOISE, uniform01
from mcsps_ros.core.plants import (acrobot_in_goal, acrobot_step, mountain_car_step, pendulum_force, pendulum_step)

# Each compiled step and its plain-Python original must agree: both are "the" definition.
STEP_FUNCTIONS = [pendulum_step, mountain_car_step, acrobot_step]


def both(fn, *args):
    """Call the compiled function and its .py_func; assert they agree; return the result."""
    compiled, plain = fn(*args), fn.py_func(*args)
    assert compiled == plain
    return compiled


class TestInvertedPendulum:
    def test_upright_at_rest_without_force_stays_put(self):
        assert both(pendulum_step, 0.0, 0.0, 0.0) == (0.0, 0.0, 0.0, False)

    def test_push_at_upright(self):
        # theta_ddot = -alpha f / (4l/3 - alpha m l) = -0.1 * 50 / (2/3 - 0.1) = -5 / 0.5666...
        th, thd, r, done = both(pendulum_step, 0.0, 0.0, 50.0)
        assert th == 0.0
        assert thd == pytest.approx(0.1 * -8.823529411764706, abs=1e-12)
        assert (r, done) == (0.0, False)

    def test_general_step_uses_old_state(self):
        th, thd = 0.3, -0.4
        f = -20.0
        # g sin th - alpha m l sin(2 th) thd^2 / 2 - alpha cos(th) f, over 4l/3 - alpha m l cos^2 th
        num = 9.8 * 0.29552020666133955 - 0.5 * 0.1 * 1.0 * 0.5646424733950354 * 0.16 \
            - 0.1 * 0.955336489125606 * -20.0
        den = 2.0 / 3.0 - 0.1 * 1.0 * 0.955336489125606 ** 2
        new_th, new_thd, r, done = both(pendulum_step, th, thd, f)
        assert new_th == pytest.approx(0.3 + 0.1 * -0.4, abs=1e-15)
        assert new_thd == pytest.approx(-0.4 + 0.1 * num / den, abs=1e-12)
        assert not done

    def test_fall_at_half_pi(self):
        # theta' = 1.5 + 0.1 * 1.0 = 1.6 >= pi/2: reward -1, episode over.
        th, _, r, done = both(pendulum_step, 1.5, 1.0, 0.0)
        assert th == pytest.approx(1.6)
        assert (r, done) == (-1.0, True)
        # Negative side too, and 1.5 is still inside.
        assert both(pendulum_step, -1.5, -1.0, 0.0)[2:] == (-1.0, True)
        assert both(pendulum_step, 1.5, 0.0, 0.0)[2:] == (0.0, False)

    def test_force_noise_is_relative_and_acts_at_zero(self):
        assert both(pendulum_force, 0, 1.0) == pytest.approx(5.0)
        assert both(pendulum_force, 0, 0.0) == pytest.approx(-5.0)
        assert both(pendulum_force, -1, 0.0) == pytest.approx(-55.0)
        assert both(pendulum_force, 1, 0.5) == pytest.approx(50.0)

    def test_class_step_draws_the_noisy_force_and_steps_by_the_equations(self):
        # Against the equations written out again in plant_equations.py, not the function the class wraps.
        plant = plants.InvertedPendulum()
        for episode in range(50):
            start = plant.initial_state(7, episode)
            assert np.all(np.abs(start) <= 0.1)
            draws = (uniform01(7, episode, 0, PURPOSE_INIT), uniform01(7, episode, 0, PURPOSE_INIT + 1))
            np.testing.assert_allclose(start, eq.pendulum_start(*draws), rtol=0, atol=1e-15)
        state = np.array([0.3, -0.4])
        forces = []
        for action in (-1, 0, 1):
            nxt, reward, done, force = plant.step(state, action, 7, 3, 11)
            # f = 50 (a + 0.1 (2u - 1)), u the noise draw of (key 7, episode 3, step 11).
            u = uniform01(7, 3, 11, PURPOSE_NOISE)
            assert force == pytest.approx(50.0 * action + 5.0 * (2.0 * u - 1.0), abs=1e-12)
            expected, expected_reward, expected_done = eq.pendulum_next(0.3, -0.4, force)
            np.testing.assert_allclose(nxt, expected, rtol=1e-13, atol=1e-15)
            assert (reward, done) == (expected_reward, expected_done) == (0.0, False)
            forces.append(force - 50.0 * action)
        assert max(forces) - min(forces) < 1e-12   # one noise draw per (key, episode, step), whatever the action
        assert plant.step(state, 0, 7, 3, 12)[3] != plant.step(state, 0, 7, 3, 11)[3]
        # A fall: reward -1 and the episode ends.
        _, reward, done, _ = plant.step(np.array([1.5, 1.0]), 1, 7, 3, 0)
        assert (reward, done) == (-1.0, True)


class TestMountainCar:
    def test_plain_step(self):
        # v' = 0 + 0.001 - 0.0025 cos(-1.5) = 0.001 - 0.0025 * 0.0707372016677029
        x, v, r, done = both(mountain_car_step, -0.5, 0.0, 1)
        assert v == pytest.approx(0.001 - 0.0025 * 0.0707372016677029, abs=1e-15)
        assert x == pytest.approx(-0.5 + v, abs=1e-15)
        assert (r, done) == (-1.0, False)

    def test_left_wall_stops_the_car(self):
        # v' = -0.02 - 0.001 - 0.0025 cos(-3.57) ~ -0.01873; x' = -1.2087 -> wall.
        assert both(mountain_car_step, -1.19, -0.02, -1) == (-1.2, 0.0, -1.0, False)

    def test_goal_parks_the_car_and_ends(self):
        # v' = 0.021 - 0.0025 cos(1.47) ~ 0.02075; x' ~ 0.5108 >= 0.5.
        assert both(mountain_car_step, 0.49, 0.02, 1) == (0.5, 0.0, 0.0, True)

    def test_velocity_clamped(self):
        # cos(3 x) = 0 at x = -pi/6: v' = 0.0695 + 0.001 = 0.0705 -> 0.07.
        x, v, _, _ = both(mountain_car_step, -math.pi / 6, 0.0695, 1)
        assert v == 0.07
        assert x == pytest.approx(-math.pi / 6 + 0.07)
        assert both(mountain_car_step, -math.pi / 6, -0.0695, -1)[1] == -0.07

    def test_initial_states_in_box(self):
        plant = plants.MountainCar()
        s = np.array([plant.initial_state(1, e) for e in range(200)])
        assert np.all((s[:, 0] >= -0.75) & (s[:, 0] <= -0.25))
        assert np.all((s[:, 1] >= -0.02) & (s[:, 1] <= 0.02))

    def test_class_step_applies_the_thrust_by_the_equations(self):
        plant = plants.MountainCar()
        for action in (-1, 0, 1):
            nxt, reward, done, thrust = plant.step(np.array([-0.5, 0.01]), action, 1, 0, 0)
            assert thrust == pytest.approx(0.001 * action, abs=1e-18)
            expected, expected_reward, expected_done = eq.car_next(-0.5, 0.01, action)
            np.testing.assert_allclose(nxt, expected, rtol=1e-13, atol=1e-16)
            assert (reward, done) == (expected_reward, expected_done)


class TestAcrobot:
    def test_hanging_at_rest_with_unit_torque(self):
        # D = [[8/3, 5/6], [5/6, 1/3]], det = 7/36, gravity and Coriolis terms vanish:
        # q_ddot = D^-1 (0, 1) = (-30/7, 96/7); one Euler step moves only the velocities.
        th1, th2, d1, d2, r, done = both(acrobot_step, 1.5 * math.pi, 0.0, 0.0, 0.0, 1.0)
        assert (th1, th2) == (1.5 * math.pi, 0.0)
        assert d1 == pytest.approx(0.01 * -30.0 / 7.0, abs=1e-12)
        assert d2 == pytest.approx(0.01 * 96.0 / 7.0, abs=1e-12)
        assert (r, done) == (0.0, False)

    def test_gravity_from_horizontal(self):
        # th1 = 0 (link 1 horizontal), th2 = 0, at rest, no torque:
        # phi1 = (0.5 + 1) 9.8 + 0.5 * 9.8 = 19.6, phi2 = 4.9;
        # q_ddot = D^-1 (-19.6, -4.9) with D = [[8/3, 5/6], [5/6, 1/3]], det = 7/36.
        det = 7.0 / 36.0
        dd1 = (-19.6 / 3.0 + 5.0 / 6.0 * 4.9) / det
        dd2 = (8.0 / 3.0 * -4.9 + 5.0 / 6.0 * 19.6) / det
        _, _, d1, d2, _, _ = both(acrobot_step, 0.0, 0.0, 0.0, 0.0, 0.0)
        assert d1 == pytest.approx(0.01 * dd1, abs=1e-12)
        assert d2 == pytest.approx(0.01 * dd2, abs=1e-12)

    def test_angles_wrap(self):
        # th1 = 4.7 + 0.01 * 10 = 4.8 > 3pi/2 -> 4.8 - 2pi; th2 = 3.1 + 0.01 * 10 = 3.2 > pi -> 3.2 - 2pi.
        th1, th2, *_ = both(acrobot_step, 4.7, 3.1, 10.0, 10.0, 0.0)
        assert th1 == pytest.approx(4.8 - 2 * math.pi, abs=1e-12)
        assert th2 == pytest.approx(3.2 - 2 * math.pi, abs=1e-12)
        th1, th2, *_ = both(acrobot_step, -1.5, -3.1, -10.0, -10.0, 0.0)
        assert th1 == pytest.approx(-1.6 + 2 * math.pi, abs=1e-12)
        assert th2 == pytest.approx(-3.2 + 2 * math.pi, abs=1e-12)

    def test_velocities_clamped(self):
        # Hanging, th2_dot at its bound 4 pi, torque +2 pushes it further: clamped back to 4 pi.
        _, _, _, d2, _, _ = both(acrobot_step, 1.5 * math.pi, 0.0, 0.0, 4 * math.pi, 2.0)
        assert d2 == 4 * math.pi
        _, _, d1, _, _, _ = both(acrobot_step, 1.5 * math.pi, 0.0, -9 * math.pi, 0.0, 2.0)
        assert d1 == -9 * math.pi

    def test_goal_box_is_inclusive(self):
        q = math.pi / 4
        h = math.pi / 2
        assert acrobot_in_goal(q, q, h, -h)
        assert acrobot_in_goal(3 * q, -q, -h, h)
        assert not acrobot_in_goal(q - 1e-9, 0.0, 0.0, 0.0)
        assert not acrobot_in_goal(h, q + 1e-9, 0.0, 0.0)
        assert not acrobot_in_goal(h, 0.0, h + 1e-9, 0.0)
        assert not acrobot_in_goal(h, 0.0, 0.0, -h - 1e-9)

    def test_reward_from_post_step_state(self):
        # Upright at rest is in the goal box; one step later it still is: reward 1.
        assert both(acrobot_step, math.pi / 2, 0.0, 0.0, 0.0, 0.0)[4] == 1.0
        # Just outside the box, moving in: the post-step state counts.
        th1 = math.pi / 4 - 0.005
        assert not acrobot_in_goal(th1, 0.0, 1.0, 0.0)
        assert both(acrobot_step, th1, 0.0, 1.0, 0.0, 0.0)[4] == 1.0

    def test_class_clamps_torque_and_steps_by_the_equations(self):
        plant = plants.Acrobot()
        s = plant.initial_state()
        assert tuple(s) == (1.5 * math.pi, 0.0, 0.0, 0.0)
        for asked, applied_torque in ((5.0, 2.0), (-7.0, -2.0), (0.7, 0.7)):
            state = np.array([1.0, 0.4, -2.0, 3.0])
            nxt, reward, done, applied = plant.step(state, asked)
            assert applied == applied_torque
            expected, expected_reward, _ = eq.acrobot_next(1.0, 0.4, -2.0, 3.0, applied_torque)
            np.testing.assert_allclose(nxt, expected, rtol=1e-13, atol=1e-15)
            assert (reward, done) == (expected_reward, False)
