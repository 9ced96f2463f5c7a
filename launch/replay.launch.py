"""Replay a recording on its ROS topics (with /clock), by default the package's example of the benchmark.

    ros2 launch mcsps_ros replay.launch.py [benchmark:=pendulum] [bag:=FILE.mcap] [speed:=1.0]
        [namespace:=/mcsps] [subscribers:=0]

subscribers:=N holds the first message until N subscribers of the state topic have matched (a message sent
before a subscriber has matched never reaches it); with 0, replay waits up to 5 s for the first.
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
    return LaunchDescription([
        DeclareLaunchArgument("benchmark", default_value="pendulum", choices=BENCHMARKS,
                              description="whose example recording to play when no bag is given"),
        DeclareLaunchArgument("bag", description="an mcsps_ros MCAP recording",
                              default_value=[PathJoinSubstitution([FindPackageShare(PACKAGE), "bags", "example_"]),
                                             benchmark, ".mcap"]),
        DeclareLaunchArgument("speed", default_value="1.0", description="playback rate, x recorded"),
        DeclareLaunchArgument("namespace", default_value="/mcsps", description="namespace to publish under"),
        DeclareLaunchArgument("subscribers", default_value="0",
                              description="start once this many state subscribers have matched (0: wait up to 5 s "
                                          "for one)"),
        Node(package=PACKAGE, executable="replay", output="screen",
             arguments=[LaunchConfiguration("bag"), "--speed", LaunchConfiguration("speed"), "--namespace",
                        LaunchConfiguration("namespace"), "--subscribers", LaunchConfiguration("subscribers")]),
    ])
