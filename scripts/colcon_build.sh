#!/usr/bin/env bash
# Build mpf_ros and mpf_ros_msgs with colcon in a fresh workspace over the venv's ROS prefix
# (ROS 2 Jazzy from PyPI wheels, see scripts/setup_venv.sh), then check the result: both
# packages import from the workspace, the launch file and parameter file are installed, and
# the workspace's localizer starts, loads a map and activates.
# Usage: scripts/colcon_build.sh [WORKSPACE]   (default: a temporary folder, removed after)
set -euo pipefail
cd "$(dirname "$0")/.."
REPO=$(pwd)
V=$REPO/.venv
command -v colcon >/dev/null || { echo "colcon is not installed (Debian: apt-get install colcon)" >&2; exit 3; }
[ -x "$V/bin/python" ] || { echo "run scripts/setup_venv.sh first" >&2; exit 3; }
WS=${1:-$(mktemp -d)}
[ -n "${1:-}" ] || trap 'rm -rf "$WS"' EXIT
mkdir -p "$WS/src/mpf_ros"
git archive HEAD | tar -x -C "$WS/src/mpf_ros"   # the committed tree, as a clone would be
cd "$WS"
export AMENT_PREFIX_PATH=$V CMAKE_PREFIX_PATH=$V PATH=$V/bin:$PATH
# msg_defs sits inside the mpf_ros package folder, where colcon does not look for packages:
# name both package paths
colcon build --paths src/mpf_ros src/mpf_ros/msg_defs --event-handlers console_direct- \
  --cmake-args -DMPF_ROS_FIX_WHEEL_TARGETS=ON -DPython3_EXECUTABLE="$V/bin/python" \
  -DBUILD_TESTING=OFF
set +u; source install/setup.bash; set -u
python - "$WS" <<'PY'
import sys
from pathlib import Path
ws = Path(sys.argv[1]) / 'install'
import mpf_ros, mpf_ros_msgs.msg
from ament_index_python.packages import get_package_prefix, get_package_share_directory
for mod in (mpf_ros, mpf_ros_msgs):
    assert Path(mod.__file__).resolve().is_relative_to(ws.resolve()), mod.__file__
assert Path(get_package_prefix('mpf_ros')) == ws / 'mpf_ros'
share = Path(get_package_share_directory('mpf_ros'))
for f in ('launch/localizer.launch.py', 'config/localizer.yaml', 'package.xml'):
    assert (share / f).is_file(), f
print('colcon workspace ok: mpf_ros from', Path(mpf_ros.__file__).parent,
      '| mpf_ros_msgs from', Path(mpf_ros_msgs.__file__).parent)
PY
python - "$WS" <<'PY'
import sys, dataclasses
from pathlib import Path
from mpf_ros.core.config import ExtractorConfig
from mpf_ros.core.eval.demo_route import make_demo_route
from mpf_ros.core.describe.extractor import FeatureExtractor
from mpf_ros.core.map.build import build_store
r = make_demo_route(60)
ex = FeatureExtractor(dataclasses.replace(ExtractorConfig(), methods=('sad', 'hog')))
build_store(r.reference[:30], ex, [f'r{i}' for i in range(30)]).save(Path(sys.argv[1]) / 'map.npz')
PY
export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST ROS_DOMAIN_ID=${ROS_DOMAIN_ID:-77}
timeout 60 "$WS/install/mpf_ros/lib/mpf_ros/localizer" --ros-args -p map_path:="$WS/map.npz" \
  -p autostart:=true >"$WS/node.log" 2>&1 &
pid=$!
for _ in $(seq 120); do grep -q 'active: listening' "$WS/node.log" && break; sleep 0.5; done
kill $pid 2>/dev/null || true; wait $pid 2>/dev/null || true
grep -q 'active: listening' "$WS/node.log" || { echo "the workspace's localizer did not activate:" >&2; cat "$WS/node.log" >&2; exit 1; }
grep -m1 'configured:' "$WS/node.log"
echo "colcon build ok"
