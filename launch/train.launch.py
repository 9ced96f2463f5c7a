"""Train with a live display: a realtime simulator and its controller show the current best while the optimizer
runs the swarm in-process (batch evaluator) and the monitor prints its progress.

    ros2 launch mcsps_ros train.launch.py [benchmark:=pendulum] [namespace:=/mcsps] [params_file:=...]

params_file defaults to the package's config/<benchmark>.yaml; each node gets it, then ``benchmark``.
The optimizer pushes every new best into the display controller; simulator and controller keep running
after the optimizer has finished (Ctrl-C stops the launch).
"""

from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.substitutions import LaunchConfiguration, PathJoinSubstitution
from launch_ros.actions import Node
from launch_ros.substitutions import FindPackageShare

PACKAGE = "mcsps_ros"
# The benchmarks of mcsps_ros.core.problems.PROBLEMS, written out: importing the package would load numpy
# and numba into the launch process. A value outside them stops the launch before any node starts.
BENCHMARKS = ["pendulum", "mountain_car", "acrobot"]


def generate_launch_description():
    benchmark = LaunchConfiguration("benchmark")
    namespace = LaunchConfiguration("namespace")
    params = [LaunchConfiguration("params_file"), {"benchmark": benchmark}]

    def node(executable, extra=None):
        return Node(package=PACKAGE, executable=executable, namespace=namespace, output="screen",
                    parameters=params + ([extra] if extra else []))

    return LaunchDescription([
        DeclareLaunchArgument("benchmark", default_value="pendulum", choices=BENCHMARKS,
                              description="the benchmark to train on"),
        DeclareLaunchArgument("namespace", default_value="/mcsps", description="namespace of all four nodes"),
        DeclareLaunchArgument("params_file", description="ROS 2 params file for every node",
                              default_value=[PathJoinSubstitution([FindPackageShare(PACKAGE), "config", benchmark]),
                                             ".yaml"]),
        node("simulator", {"mode": "realtime"}),
        node("controller"),
        Node(package=PACKAGE, executable="monitor", namespace=namespace, output="screen"),
        node("optimizer", {"evaluator": "batch"}),
    ])
