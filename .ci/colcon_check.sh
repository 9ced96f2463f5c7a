#!/usr/bin/env bash
# The two install routes build the same package:
#  1. colcon (as on a ROS 2 Jazzy install): `colcon build`, `source install/setup.bash`, then the
#     installed lib/mcsps_ros/optimizer runs a tiny pendulum search and writes its MCAP, which the
#     installed replay renders; package.xml, config/ and msg_docs/ are in share/mcsps_ros.
#  2. pip (a non-editable install): the executables land in <prefix>/bin, not in lib/mcsps_ros
#     (setup.cfg's [install] install_scripts is for colcon only).
# Runs with the environment's `python` first on PATH (.ci/run puts the CI venv there); installs colcon
# and ament_package from PyPI into it if missing. Everything is built in a temporary folder: the
# repository gets no build/, install/ or log/.
set -euo pipefail

REPO="$(cd "$(dirname "$0")/.." && pwd)"
PYTHON="$(command -v python)"
WORK="$(mktemp -d "${TMPDIR:-/tmp}/mcsps_colcon.XXXXXX")"
trap 'rm -rf "$WORK"' EXIT
say() { echo "colcon_check: $*"; }
fail() { echo "colcon_check: FAILED: $*" >&2; exit 1; }

if ! "$PYTHON" -c "import colcon_core, colcon_ros, colcon_bash, ament_package" 2>/dev/null; then
    say "installing colcon-core colcon-ros colcon-bash ros-jazzy-ament-package"
    "$PYTHON" -m pip install -q colcon-core colcon-ros colcon-bash ros-jazzy-ament-package \
        >"$WORK/pip-colcon.log" 2>&1 || { tail -30 "$WORK/pip-colcon.log"; fail "pip install colcon"; }
fi

# Copy the package's files (tracked and new, not ignored): colcon must not crawl a venv's share/*/package.xml.
mkdir -p "$WORK/src/mcsps_ros"
if git -C "$REPO" rev-parse --git-dir >/dev/null 2>&1; then
    (cd "$REPO" && git ls-files -z --cached --others --exclude-standard \
        | tar --null --ignore-failed-read -T - -cf -) | tar -C "$WORK/src/mcsps_ros" -xf -
else
    tar -C "$REPO" --exclude=.git --exclude=.venv --exclude=venv --exclude=build --exclude=install \
        --exclude=log -cf - . | tar -C "$WORK/src/mcsps_ros" -xf -
fi

# Isolated ROS graph for the run, logs out of the way.
export ROS_DOMAIN_ID="${ROS_DOMAIN_ID:-$((150 + RANDOM % 80))}"
export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
export ROS_LOG_DIR="$WORK/ros_log"

say "colcon build in $WORK"
(cd "$WORK" && colcon --log-base "$WORK/log" build --base-paths src --build-base build --install-base install \
    --event-handlers console_direct- >"$WORK/build.log" 2>&1) || { tail -40 "$WORK/build.log"; fail "colcon build"; }

INSTALL="$WORK/install"
SHARE="$INSTALL/mcsps_ros/share/mcsps_ros"
for f in package.xml config/pendulum.yaml config/mountain_car.yaml config/acrobot.yaml; do
    [ -f "$SHARE/$f" ] || fail "share/mcsps_ros/$f was not installed"
done
for f in "$WORK"/src/mcsps_ros/msg_docs/*.md; do
    [ -e "$f" ] || continue
    [ -f "$SHARE/msg_docs/$(basename "$f")" ] || fail "share/mcsps_ros/msg_docs/$(basename "$f") was not installed"
done
for f in launch/train.launch.py launch/train_ros.launch.py launch/replay.launch.py bags/example_pendulum.mcap \
         bags/example_mountain_car.mcap bags/example_acrobot.mcap; do
    [ -f "$SHARE/$f" ] || fail "share/mcsps_ros/$f was not installed"
done
for exe in optimizer simulator controller monitor replay; do
    [ -x "$INSTALL/mcsps_ros/lib/mcsps_ros/$exe" ] || fail "lib/mcsps_ros/$exe was not installed"
done

# What `ros2 run mcsps_ros optimizer --ros-args --params-file ...` runs, from a clean directory.
(
    set +u  # setup.bash reads unset variables
    # shellcheck disable=SC1091
    source "$INSTALL/setup.bash"
    set -u
    cd "$WORK"
    where="$(python -c 'import mcsps_ros, os; print(os.path.realpath(mcsps_ros.__file__))')"
    case "$where" in "$INSTALL"/*) ;; *) fail "mcsps_ros imported from $where, not from the colcon install";; esac
    LIB="$INSTALL/mcsps_ros/lib/mcsps_ros"
    say "running the installed optimizer (2 iterations)"
    # A second params file on top of the installed one, as a user overriding several values would.
    cat >"$WORK/tiny.yaml" <<YAML
/**/optimizer:
  ros__parameters:
    iterations: 2
    retest_trajectories: 5
    bag_episodes: 1
    bag_path: "$WORK/optimizer.mcap"
YAML
    status=0
    timeout 300 "$LIB/optimizer" --ros-args --params-file "$SHARE/config/pendulum.yaml" \
        --params-file "$WORK/tiny.yaml" >"$WORK/optimizer.log" 2>&1 || status=$?
    [ "$status" -eq 0 ] || { tail -30 "$WORK/optimizer.log"; fail "installed optimizer exited $status"; }
    [ -s "$WORK/optimizer.mcap" ] || { tail -30 "$WORK/optimizer.log"; fail "the optimizer wrote no MCAP"; }
    python -c "import sys; from mcsps_ros.recording.bag import read_recording as r; m = r(sys.argv[1]).metadata
assert m['iterations'] == 2 and m['benchmark'] == 'pendulum', m" "$WORK/optimizer.mcap" \
        || fail "the optimizer's MCAP is not the tiny run's"
    timeout 120 "$LIB/replay" "$WORK/optimizer.mcap" --png "$WORK/optimizer.png" >/dev/null \
        || fail "installed replay could not render the optimizer's MCAP"
)
say "colcon route OK"

# pip route: a regular (wheel) install puts the console scripts in <venv>/bin. A venv of its own: pip
# install --prefix would uninstall the package from the running environment.
say "pip install (non-editable) into a scratch venv"
"$PYTHON" -m venv --without-pip "$WORK/pipvenv"
"$PYTHON" -m pip --python "$WORK/pipvenv/bin/python" install -q --no-deps "$WORK/src/mcsps_ros" \
    >"$WORK/pip.log" 2>&1 || { tail -30 "$WORK/pip.log"; fail "pip install"; }
for exe in optimizer simulator controller monitor replay train; do
    [ -x "$WORK/pipvenv/bin/$exe" ] || fail "pip route: bin/$exe missing (install_scripts leaked into the wheel?)"
done
[ ! -e "$WORK/pipvenv/lib/mcsps_ros" ] || fail "pip route: executables went to lib/mcsps_ros"
for f in config/pendulum.yaml launch/train.launch.py bags/example_acrobot.mcap; do
    [ -f "$WORK/pipvenv/share/mcsps_ros/$f" ] || fail "pip route: share/mcsps_ros/$f missing"
done
(cd "$WORK" && "$PYTHON" -c "import mcsps_ros") || fail "the running environment lost mcsps_ros"
say "pip route OK"
