"""Train through ROS: every fitness estimate runs through a lockstep simulator/controller pair (ros evaluator),
all three processes pinned to one CPU (about 1.4x faster than spread over two, docs/ros.md). The launch ends
when the optimizer does.

    ros2 launch mcsps_ros train_ros.launch.py [benchmark:=pendulum] [namespace:=/mcsps] [params_file:=...]
        [cpu:=0]
"""

from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, EmitEvent, RegisterEventHandler
from launch.event_handlers import OnProcessExit
from launch.events import Shutdown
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
    cpu = LaunchConfiguration("cpu")

    def node(executable, extra):
        return Node(package=PACKAGE, executable=executable, namespace=namespace, output="screen",
                    parameters=[LaunchConfiguration("params_file"), {"benchmark": benchmark, "cpu": cpu, **extra}])

    optimizer = node("optimizer", {"evaluator": "ros"})
    return LaunchDescription([
        DeclareLaunchArgument("benchmark", default_value="pendulum", choices=BENCHMARKS,
                              description="the benchmark to train on"),
        DeclareLaunchArgument("namespace", default_value="/mcsps", description="namespace of the three nodes"),
        DeclareLaunchArgument("params_file", description="ROS 2 params file for every node",
                              default_value=[PathJoinSubstitution([FindPackageShare(PACKAGE), "config", benchmark]),
                                             ".yaml"]),
        DeclareLaunchArgument("cpu", default_value="0", description="the CPU all three run on (-1: any)"),
        node("simulator", {"mode": "lockstep"}),
        node("controller", {}),
        optimizer,
        RegisterEventHandler(OnProcessExit(target_action=optimizer, on_exit=[EmitEvent(event=Shutdown())])),
    ])
