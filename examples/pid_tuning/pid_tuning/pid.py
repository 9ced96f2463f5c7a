"""A discrete PID speed controller with output saturation and anti-windup. Plain Python, no ROS.

For a sample taken ``dt`` seconds after the previous one (``dt = 0`` for the first sample after
:meth:`PID.reset`), with error e = setpoint - measurement:

    integral   += e dt                                   (backward rectangle; nothing on the first sample)
    derivative  = -(measurement - previous) / dt         (0 on the first sample)
    u           = kp e + ki integral + kd derivative     clamped to [-output_limit, output_limit]

The derivative is taken of the measurement, not of the error: a step of the set-point then gives no
derivative kick (a spike of kd * step / dt volts), and between set-point steps the two are the same.
Anti-windup by clamping (conditional integration): when the unclamped output is beyond a limit and the error
would drive it further that way, the integral keeps its value for that sample, so it does not grow while the
actuator is saturated and the output leaves the limit as soon as the error changes sign.

Units for the motor of this example: error [rad/s], output [V], so kp [V s/rad], ki [V/rad], kd [V s^2/rad].
"""


def sample_interval(previous_stamp_ns, stamp_ns):
    """Seconds between two measurement stamps given in integer nanoseconds (exact integers, one rounding)."""
    return (stamp_ns - previous_stamp_ns) / 1e9


class PID:
    """The PID law of the module docstring; ``kp``, ``ki``, ``kd`` and ``output_limit`` may be changed
    between samples (the controller node changes them only at an episode's start)."""

    def __init__(self, kp, ki, kd, output_limit):
        self.kp = kp
        self.ki = ki
        self.kd = kd
        self.output_limit = output_limit
        self.reset()

    def reset(self):
        """Forget the past: integral 0, no previous sample."""
        self.integral = 0.0
        self.previous_measurement = None

    def command(self, setpoint, measurement, dt):
        """The output for one sample: ``dt`` [s] since the previous sample (0.0 for the first one)."""
        error = setpoint - measurement
        if self.previous_measurement is None or dt <= 0.0:
            derivative = 0.0
            candidate = self.integral
        else:
            derivative = -(measurement - self.previous_measurement) / dt
            candidate = self.integral + error * dt
        self.previous_measurement = measurement
        limit = self.output_limit
        unclamped = self.kp * error + self.ki * candidate + self.kd * derivative
        if (unclamped > limit and error > 0.0) or (unclamped < -limit and error < 0.0):
            # Integrating this error would push further into saturation: hold the integral.
            unclamped = self.kp * error + self.ki * self.integral + self.kd * derivative
        else:
            self.integral = candidate
        return min(max(unclamped, -limit), limit)
