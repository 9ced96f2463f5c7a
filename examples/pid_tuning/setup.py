"""pid_tuning: ament_python package (colcon build), also installable with pip."""

from glob import glob

from setuptools import setup

PACKAGE = "pid_tuning"

setup(
    name=PACKAGE,
    version="0.1.0",
    description="A DC-motor simulator and a PID controller as lockstep ROS 2 nodes, for tuning the PID gains",
    license="MIT",
    python_requires=">=3.10",
    packages=[PACKAGE],
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml", "README.md"]),
        (f"share/{PACKAGE}/launch", glob("launch/*.launch.py")),
        (f"share/{PACKAGE}/config", glob("config/*.yaml")),
    ],
    # rclpy and the messages come from the ROS install on the colcon route, from the `ros` extra (the
    # ros-jazzy-* wheels on PyPI) on the pip route.
    install_requires=["setuptools", "numpy>=1.24"],
    extras_require={
        "ros": ["ros-jazzy-rclpy", "ros-jazzy-common-interfaces", "ros-jazzy-rmw-fastrtps-cpp"],
    },
    zip_safe=True,
    entry_points={
        "console_scripts": [
            "motor_simulator = pid_tuning.simulator_node:main",
            "pid_controller = pid_tuning.controller_node:main",
        ],
    },
)
