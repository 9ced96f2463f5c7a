"""Replay a recording on its ROS topics (with /clock), by default the package's example of the benchmark.

    ros2 launch mcsps_ros replay.launch.py [benchmark:=pendulum] [bag:=FILE.mcap] [speed:=1.0]
        [namespace:=/mcsps]
"""

from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.substitutions import LaunchConfiguration, PathJoinSubstitution
from launch_ros.actions import Node
from launch_ros.substitutions import FindPackageShare

PACKAGE = "mcsps_ros"


def generate_launch_description():
    benchmark = LaunchConfiguration("benchmark")
    return LaunchDescription([
        DeclareLaunchArgument("benchmark", default_value="pendulum",
                              description="whose example recording to play when no bag is given"),
        DeclareLaunchArgument("bag", description="an mcsps_ros MCAP recording",
                              default_value=PathJoinSubstitution([FindPackageShare(PACKAGE), "bags",
                                                                  ["example_", benchmark, ".mcap"]])),
        DeclareLaunchArgument("speed", default_value="1.0", description="playback rate, x recorded"),
        DeclareLaunchArgument("namespace", default_value="/mcsps", description="namespace to publish under"),
        Node(package=PACKAGE, executable="replay", output="screen",
             arguments=[LaunchConfiguration("bag"), "--speed", LaunchConfiguration("speed"), "--namespace",
                        LaunchConfiguration("namespace")]),
    ])
