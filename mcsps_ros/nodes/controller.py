"""``controller`` node: answers every state with the command of the current policy.

The policy is the core's (Gibbs RBF for the pendulum and the mountain car,
RBF/LQR for the acrobot); its parameters are the double-array ROS parameter
``policy_parameters``, so they can be read and swapped like any parameter. A
swap with the wrong length or a non-finite entry is refused with the core's
reason (``SetParametersResult(successful=False)``) and the old policy keeps
running.

The Gibbs policy's toss for the state at ``step`` of ``episode`` is
``uniform01(key, episode, step, PURPOSE_ACTION)``, read from the state's tag,
exactly as in the batch engine, and the command (a ``JointState`` whose
``effort[0]`` is the action or torque) carries the same tag, so the simulator
applies it to that step only. A state without a tag (a foreign publisher)
uses key 0, episode 0 and a local step counter and gets an untagged command.
The final state of an episode gets no command. States that are not states of
this benchmark (wrong lengths, non-finite values, a malformed tag) are
dropped with a logged reason (:mod:`.inbound`). States and commands travel as
CDR bytes (:mod:`.cdr`): rclpy's message objects would cost most of a
lockstep step.
"""

if __name__ == "__main__":  # python -m: the signal handler goes in before the imports below
    from mcsps_ros.entry import controller as _entry

    raise SystemExit(_entry())


from rcl_interfaces.msg import ParameterDescriptor, SetParametersResult
from rclpy.node import Node
from sensor_msgs.msg import JointState

from .. import config, topics
from .. import stopping
from ..core import warmup
from ..core.problems import make_problem
from . import cdr, inbound
from .common import STREAM_QOS, declare_parameters, run_node


class ControllerNode(Node):
    """The policy under ``/mcsps`` (remap ``__ns`` for more); see ``msg_docs/controller.md``."""

    def __init__(self, **kwargs):
        kwargs.setdefault("namespace", topics.DEFAULT_NAMESPACE)
        super().__init__("controller", **kwargs)
        p = declare_parameters(self, "controller")
        self.benchmark = p["benchmark"]
        self.problem = make_problem(self.benchmark)
        spec = config.SCHEMA["controller"][topics.POLICY_PARAMETER]
        value = self.declare_parameter(topics.POLICY_PARAMETER, [0.0] * self.problem.n_parameters,
                                       ParameterDescriptor(description=spec.doc)).value
        try:
            self.params = self.problem.check_parameters(value)[0]
        except ValueError as exc:
            raise config.ConfigError(f"node {self.get_fully_qualified_name()}: parameter "
                                     f"'{topics.POLICY_PARAMETER}': {exc}") from None
        # Compile (or load) the policy kernel now, not on the first state of an episode.
        with stopping.prompt_exit("compiling the kernels", status=0):  # a serving node stops with 0
            warmup.compile_kernels(self.benchmark, role="controller", log=self.get_logger().info)
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self.command_pub = self.create_publisher(JointState, topics.COMMAND, STREAM_QOS)
        self.command_encoder = cdr.JointStateEncoder([topics.command_joint(self.benchmark)])
        self.drops = inbound.DropLog(self.get_logger())
        self.create_subscription(JointState, topics.STATE, inbound.guarded(self.drops, topics.STATE, self._on_state),
                                 STREAM_QOS, raw=True)
        self.untagged_step = 0
        self.swaps = 0
        self.get_logger().info(f"{self.benchmark} controller, {self.problem.n_parameters} policy parameters")

    def _on_set_parameters(self, parameters):
        for parameter in parameters:
            if parameter.name != topics.POLICY_PARAMETER:
                continue
            try:
                params = self.problem.check_parameters(parameter.value)[0]
            except ValueError as exc:
                self.get_logger().warning(f"policy swap refused, the old policy keeps running: {exc}")
                return SetParametersResult(successful=False, reason=str(exc))
            # Refusals happen before this line, so a refused swap leaves the old policy in place.
            self.params = params.copy()
            self.swaps += 1
            # The ros evaluator swaps for every particle: one line per 5 s, with the count.
            self.get_logger().info(f"policy swapped ({self.swaps} swaps so far)", throttle_duration_sec=5.0)
        return SetParametersResult(successful=True)

    def _on_state(self, serialized):
        state = inbound.state(serialized, self.benchmark)
        if state.tag is None:
            key, episode, step, final = 0, 0, self.untagged_step, False
            self.untagged_step += 1
            frame_id = ""
        else:
            key, episode, step, final = state.tag
            frame_id = state.frame_id
        if final:
            return
        command = self.problem.command(self.params, state.values, key, episode, step)
        self.command_pub.publish(self.command_encoder.encode(max(state.stamp_ns, 0), frame_id, efforts=(command,)))


def main(argv=None):
    return run_node("controller", ControllerNode, argv)

