"""mcsps_ros: ament_python package, also installable with pip."""

import os
import sysconfig
from glob import glob

from setuptools import find_packages, setup

PACKAGE = "mcsps_ros"
# site-packages relative to the install prefix (data_files are installed under the prefix)
SITE_PACKAGES = os.path.relpath(sysconfig.get_path("purelib"), sysconfig.get_path("data"))
# Blocks SIGINT / SIGTERM in our executables from the interpreter's start (see mcsps_ros/entry.py).
SITE_HOOK = "share/site/00-mcsps_ros-signals.pth"
CMDCLASS = {}
try:
    from setuptools.command.editable_wheel import editable_wheel
except ImportError:  # setuptools < 64: no PEP 660 editable installs
    editable_wheel = None


class _WithSiteHook:
    """An editable install's strategy that also puts the site hook into the wheel's root (site-packages)."""

    def __init__(self, strategy):
        self.strategy = strategy

    def __call__(self, wheel, files, mapping):
        self.strategy(wheel, files, mapping)
        with open(os.path.join(os.path.dirname(os.path.abspath(__file__)), SITE_HOOK), "rb") as f:
            wheel.writestr(os.path.basename(SITE_HOOK), f.read())

    def __enter__(self):
        self.strategy.__enter__()
        return self

    def __exit__(self, *exc):
        return self.strategy.__exit__(*exc)


if editable_wheel is not None and hasattr(editable_wheel, "_select_strategy"):
    class EditableWheelWithSiteHook(editable_wheel):
        """``pip install -e``: setuptools leaves data_files out of editable wheels; the site hook goes in anyway."""

        def _select_strategy(self, *args, **kwargs):
            return _WithSiteHook(super()._select_strategy(*args, **kwargs))

    CMDCLASS["editable_wheel"] = EditableWheelWithSiteHook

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
        # The site hook that blocks SIGINT / SIGTERM from the interpreter's start until mcsps_ros/entry.py has
        # put in its handler (read there); only a site-packages folder runs it.
        (SITE_PACKAGES, [SITE_HOOK]),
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
        "gym": ["gymnasium>=1.0"],   # train/experiment --gym ENV_ID
        "baselines": ["cma>=3.3", "nevergrad>=1.0"],   # experiment --method cmaes / nevergrad:NAME
        "test": ["pytest>=8", "pytest-xdist>=3.6", "psutil>=5", "hypothesis>=6", "rosbags>=0.9", "matplotlib>=3.7",
                 "mcap>=1.1", "mcap-ros2-support>=0.5", "foxglove-sdk>=0.30", "websockets>=12",
                 "dask[distributed]>=2024.1", "gymnasium>=1.0", "cma>=3.3", "nevergrad>=1.0", "scipy>=1.10",
                 "wheel"],   # tests/test_plugins.py builds examples/cartpole without build isolation
    },
    zip_safe=True,
    cmdclass=CMDCLASS,
    # Every executable starts in mcsps_ros/entry.py, which puts in the signal handler before the heavy imports.
    entry_points={
        "console_scripts": [
            f"train = {PACKAGE}.entry:train",
            f"optimizer = {PACKAGE}.entry:optimizer",
            f"simulator = {PACKAGE}.entry:simulator",
            f"controller = {PACKAGE}.entry:controller",
            f"monitor = {PACKAGE}.entry:monitor",
            f"fleet = {PACKAGE}.entry:fleet",
            f"bridge = {PACKAGE}.entry:bridge",
            f"replay = {PACKAGE}.entry:replay",
            f"experiment = {PACKAGE}.entry:experiment",
            f"report = {PACKAGE}.entry:report",
        ],
    },
)
