"""mcsps_ros: ament_python package, also installable with pip."""

from glob import glob

from setuptools import find_packages, setup

PACKAGE = "mcsps_ros"

setup(
    name=PACKAGE,
    version="0.1.0",
    description="Monte-Carlo Swarm Policy Search for ROS 2: simulator, controller and optimizer nodes",
    license="MIT",
    python_requires=">=3.10",
    packages=find_packages(exclude=["tests", "tests.*", "benchmarks"]),
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/foxglove", glob("share/foxglove/*.json")),   # the Foxglove layout
        (f"share/{PACKAGE}/config", glob("config/*.yaml")),
        (f"share/{PACKAGE}/msg_docs", glob("msg_docs/*.md")),
        (f"share/{PACKAGE}/launch", glob("launch/*.launch.py")),
        (f"share/{PACKAGE}/bags", glob("bags/example_*.mcap") + ["bags/README.md"]),
    ],
    # ROS itself (rclpy, messages) comes from the ROS install on the colcon route and
    # from the `ros` extra (PyPI wheels) on the pip route.
    install_requires=["setuptools", "numpy>=1.24", "scipy>=1.10", "numba>=0.59", "PyYAML>=6"],
    extras_require={
        "ros": ["ros-jazzy-rclpy", "ros-jazzy-common-interfaces", "ros-jazzy-rmw-fastrtps-cpp",
                "mcap>=1.1", "mcap-ros2-support>=0.5"],
        "plots": ["matplotlib>=3.7"],
        "foxglove": ["foxglove-sdk>=0.30"],   # the bridge executable (live view in Foxglove)
        "cluster": ["dask[distributed]>=2024.1"],   # experiment --scheduler; the `dask` command
        "test": ["pytest>=7", "psutil>=5", "hypothesis>=6", "rosbags>=0.9", "matplotlib>=3.7", "mcap>=1.1",
                 "mcap-ros2-support>=0.5", "foxglove-sdk>=0.30", "websockets>=12",
                 "dask[distributed]>=2024.1"],
    },
    zip_safe=True,
    entry_points={
        "console_scripts": [
            f"train = {PACKAGE}.train:main",
            f"optimizer = {PACKAGE}.nodes.optimizer:main",
            f"simulator = {PACKAGE}.nodes.simulator:main",
            f"controller = {PACKAGE}.nodes.controller:main",
            f"monitor = {PACKAGE}.nodes.monitor:main",
            f"fleet = {PACKAGE}.nodes.fleet:main",
            f"bridge = {PACKAGE}.nodes.bridge:main",
            f"replay = {PACKAGE}.recording.replay:main",
            f"experiment = {PACKAGE}.reproduction.experiment:main",
            f"report = {PACKAGE}.reproduction.report:main",
        ],
    },
)
