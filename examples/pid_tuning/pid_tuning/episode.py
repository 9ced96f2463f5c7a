"""One whole episode offline: what ``motor_simulator`` and ``pid_controller`` compute together through ROS,
with the same float operations in the same order, so the summed reward is the same double bit for bit.

Through ROS, at each step k the simulator publishes the speed w_k, the set-point w_ref,k and the stamp k dt
(in integer nanoseconds); the controller turns them into a voltage (resetting its PID at the stamp 0, its
sample interval from the stamps); the simulator applies it and adds the step's reward to the return, a float64
running sum from 0.0 in step order. Here the same objects do the same in one loop. Use it to test, to plot, or
to tune the gains offline (e.g. with scipy.optimize) and compare with what the optimizer finds through ROS.
"""

from .motor import DT, EPISODE_STEPS, V_MAX, Motor
from .pid import PID, sample_interval

DEFAULT_GAINS = (0.2, 2.0, 0.0)     # (kp, ki, kd): the controller's hand-set defaults
OUTPUT_LIMIT = V_MAX                # the controller's default output limit [V]


def run_episode(kp, ki, kd, seed, steps=EPISODE_STEPS, dt=DT, output_limit=OUTPUT_LIMIT, trace=None):
    """(return, n_steps) of the episode ``seed`` (an int >= 0) of ``steps`` steps of ``dt`` seconds under the
    PID gains ``kp`` [V s/rad], ``ki`` [V/rad], ``kd`` [V s^2/rad] with the output clamped to
    ``output_limit`` [V]. The return is the sum of the rewards (motor.py; higher is better, 0 at best).

    ``trace``: a list to which each step's (time [s], set-point [rad/s], speed [rad/s], voltage [V], reward)
    is appended, the speed being the one the controller saw.
    """
    motor = Motor(dt)
    motor.reset(seed, steps)
    pid = PID(kp, ki, kd, output_limit)
    total = 0.0
    previous_stamp = 0
    while not motor.done:
        stamp = motor.time_ns
        if stamp == 0:                   # the controller's episode start: its PID state forgotten
            pid.reset()
            interval = 0.0
        else:
            interval = sample_interval(previous_stamp, stamp)
        previous_stamp = stamp
        setpoint, speed = motor.setpoint_speed, motor.speed
        voltage = pid.command(setpoint, speed, interval)
        reward = motor.step(voltage)
        total += reward
        if trace is not None:
            trace.append((stamp / 1e9, setpoint, speed, motor.applied_voltage, reward))
    return total, motor.k
