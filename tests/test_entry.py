"""The console scripts' way in (mcsps_ros.entry): without ROS 2, and a node's ``main()`` called in-process."""

import os
import signal
import subprocess
import sys
import time

import pytest

pytestmark = pytest.mark.ros  # starts the ROS executables (and, in-process, a controller)

ROS_EXECUTABLES = ("optimizer", "simulator", "controller", "monitor", "fleet", "bridge")
INSTALL = "pip install 'mcsps_ros[ros]', or source the setup script of a ROS 2 Jazzy install"

# On PYTHONPATH, for both interpreters of a start (the ROS wheels re-exec it): `import rclpy` fails as it does
# where the `ros` extra is not installed.
NO_ROS_SITECUSTOMIZE = '''
import sys


class NoRos:
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] == "rclpy":
            raise ModuleNotFoundError(f"No module named {name!r}", name=name)
        return None


sys.meta_path.insert(0, NoRos())
'''


def console_script(name):
    path = os.path.join(os.path.dirname(sys.executable), name)
    assert os.path.exists(path), f"{path}: the package's console scripts are not installed (pip install -e .)"
    return path


@pytest.mark.parametrize("name", ROS_EXECUTABLES)
def test_without_ros_an_executable_says_what_to_install_and_exits_2(tmp_path, name):
    (tmp_path / "sitecustomize.py").write_text(NO_ROS_SITECUSTOMIZE)
    env = {**os.environ, "PYTHONPATH": str(tmp_path)}
    done = subprocess.run([console_script(name)], capture_output=True, text=True, timeout=120, env=env,
                          cwd=tmp_path)
    assert (done.returncode, done.stdout, done.stderr) == (2, "", f"{name}: ROS 2 is not installed: {INSTALL}\n")


def test_without_ros_train_still_runs(tmp_path):
    (tmp_path / "sitecustomize.py").write_text(NO_ROS_SITECUSTOMIZE)
    env = {**os.environ, "PYTHONPATH": str(tmp_path)}
    done = subprocess.run([console_script("train"), "--iterations", "1", "--swarm-size", "2", "--retest", "2",
                           "--no-final-selection"], capture_output=True, text=True, timeout=300, env=env)
    assert done.returncode == 0, done.stderr
    assert done.stdout.splitlines()[-1].startswith("final best: "), done.stdout


def test_without_ros_replay_renders_but_publishing_says_what_to_install(tmp_path):
    (tmp_path / "sitecustomize.py").write_text(NO_ROS_SITECUSTOMIZE)
    env = {**os.environ, "PYTHONPATH": str(tmp_path)}
    bag = os.path.join(os.path.dirname(__file__), "..", "bags", "example_mountain_car.mcap")
    done = subprocess.run([console_script("replay"), bag], capture_output=True, text=True, timeout=120, env=env)
    assert (done.returncode, done.stdout) == (2, ""), done.stderr
    assert done.stderr == "replay: error: rclpy is not installed (pip install 'mcsps_ros[ros,plots]')\n"
    png = tmp_path / "car.png"
    done = subprocess.run([console_script("replay"), bag, "--png", str(png)], capture_output=True, text=True,
                          timeout=300, env=env)
    assert done.returncode == 0 and png.stat().st_size > 0, done.stderr


def test_a_node_that_rcl_refuses_is_one_line_and_exit_2(tmp_path):
    # Security enforced with an enclave that holds no keys: rcl refuses the node (the PyPI middleware has no
    # security at all; a ROS install's would miss the certificates), which used to end in a traceback.
    (tmp_path / "keystore" / "enclaves" / "mcsps").mkdir(parents=True)
    env = {**os.environ, "ROS_SECURITY_ENABLE": "true", "ROS_SECURITY_STRATEGY": "Enforce",
           "ROS_SECURITY_KEYSTORE": str(tmp_path / "keystore")}
    done = subprocess.run([console_script("controller"), "--ros-args", "--enclave", "/mcsps"], capture_output=True,
                          text=True, timeout=120, env=env, cwd=tmp_path)
    assert done.returncode == 2, done.stderr
    assert "Traceback" not in done.stderr, done.stderr
    assert done.stderr.splitlines()[-1].startswith("controller: cannot start: "), done.stderr


def test_a_ros_module_missing_from_an_install_is_named():
    from mcsps_ros import entry

    assert entry.ros_problem(ModuleNotFoundError("No module named 'rclpy'", name="rclpy")) == "ROS 2 is not installed"
    assert (entry.ros_problem(ModuleNotFoundError("No module named 'sensor_msgs.msg'", name="sensor_msgs.msg"))
            == "ROS 2 is not installed whole (no module sensor_msgs)")
    assert entry.ros_problem(ModuleNotFoundError("No module named 'numpy'", name="numpy")) is None
    assert (entry.ros_problem(ImportError("librcl.so: cannot open shared object file"), importing_rclpy=True)
            == "ROS 2 cannot be loaded (librcl.so: cannot open shared object file)")


IN_PROCESS = r"""
import signal, sys, time
from mcsps_ros.nodes import common, controller

before = signal.getsignal(signal.SIGINT)
status = controller.main(["controller", "--ros-args", "-r", "__ns:=" + sys.argv[1]])
print(f"main returned {status}; handlers restored: {signal.getsignal(signal.SIGINT) is before}", flush=True)
time.sleep(common.SHUTDOWN_LIMIT + 5.0)  # past the clean-up bound run_node armed: it must be off now
print("alive", flush=True)
"""


def test_main_called_in_process_returns_and_leaves_the_process_alone(tmp_path):
    """``controller.main()`` in a program that goes on: after its stop it returns, the program's signal
    handlers are back, and the program is still alive past the clean-up bound (which once killed it)."""
    script = tmp_path / "host.py"
    script.write_text(IN_PROCESS)
    out_path, err_path = tmp_path / "host.out", tmp_path / "host.err"
    with open(out_path, "w") as out, open(err_path, "w") as err:
        proc = subprocess.Popen([sys.executable, str(script), f"/inprocess_{os.getpid()}"], stdout=out, stderr=err,
                                env=os.environ.copy(), start_new_session=True)
    try:
        deadline = time.monotonic() + 120
        while " controller, " not in err_path.read_text():  # the node serves
            assert proc.poll() is None, err_path.read_text()
            assert time.monotonic() < deadline, err_path.read_text()
            time.sleep(0.05)
        proc.send_signal(signal.SIGINT)
        code = proc.wait(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    err_text = err_path.read_text()
    assert code == 0, err_text
    assert out_path.read_text().splitlines() == ["main returned 0; handlers restored: True", "alive"], err_text
    assert "Timeout (" not in err_text and "Traceback" not in err_text, err_text
