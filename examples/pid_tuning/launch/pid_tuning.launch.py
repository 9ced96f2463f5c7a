"""The motor simulator and the PID controller; with tune:=true also the mcsps_ros optimizer, which tunes the
controller's gains with config/task.yaml (and the launch ends when it does).

    ros2 launch pid_tuning pid_tuning.launch.py [namespace:=/] [tune:=false] [task_file:=...]

The task file names the nodes, the service and the topics by absolute names in the root namespace: with
another namespace, write that namespace into the task file's names too.
"""

from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, EmitEvent, RegisterEventHandler
from launch.conditions import IfCondition
from launch.event_handlers import OnProcessExit
from launch.events import Shutdown
from launch.substitutions import LaunchConfiguration, PathJoinSubstitution
from launch_ros.actions import Node
from launch_ros.substitutions import FindPackageShare

PACKAGE = "pid_tuning"


def generate_launch_description():
    namespace = LaunchConfiguration("namespace")
    tune = LaunchConfiguration("tune")
    optimizer = Node(package="mcsps_ros", executable="optimizer", namespace="/mcsps", output="screen",
                     parameters=[LaunchConfiguration("task_file")], condition=IfCondition(tune))
    return LaunchDescription([
        DeclareLaunchArgument("namespace", default_value="/", description="namespace of the simulator and controller"),
        DeclareLaunchArgument("tune", default_value="false", choices=["true", "false"],
                              description="also run the mcsps_ros optimizer on the task file"),
        DeclareLaunchArgument("task_file", description="the optimizer's params file (tune:=true)",
                              default_value=PathJoinSubstitution([FindPackageShare(PACKAGE), "config", "task.yaml"])),
        Node(package=PACKAGE, executable="motor_simulator", namespace=namespace, output="screen"),
        Node(package=PACKAGE, executable="pid_controller", namespace=namespace, output="screen"),
        optimizer,
        RegisterEventHandler(OnProcessExit(target_action=optimizer, on_exit=[EmitEvent(event=Shutdown())]),
                             condition=IfCondition(tune)),
    ])
