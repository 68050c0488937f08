#!/usr/bin/env bash
# Create .venv in the repository root and install mpf_ros with every dependency pinned.
# Idempotent: rerunning it reuses the venv and installs only what changed.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  "$PY" -m venv .venv
fi
.venv/bin/python -m pip install -q --upgrade pip >/dev/null
.venv/bin/python -m pip install -q -r requirements.txt
.venv/bin/python -m pip install -q --no-deps .

# Build the message package (an ament_cmake interface package) into the venv prefix.
if ! .venv/bin/python -c 'import mpf_ros_msgs.msg' 2>/dev/null || \
   [ msg_defs/msg/Match.msg -nt .venv/share/mpf_ros_msgs/msg/Match.msg ]; then
  command -v cmake >/dev/null || { echo "cmake is needed to build msg_defs (apt-get install cmake g++)" >&2; exit 1; }
  V=$(pwd)/.venv
  B=$(mktemp -d)
  (cd "$B" && CMAKE_PREFIX_PATH=$V cmake "$OLDPWD/msg_defs" -DCMAKE_INSTALL_PREFIX="$V" \
     -DPython3_EXECUTABLE="$V/bin/python" -DMPF_ROS_FIX_WHEEL_TARGETS=ON -DBUILD_TESTING=OFF \
     >"$B/cmake.log" 2>&1 && make -j2 install >"$B/make.log" 2>&1) || {
    echo "building msg_defs failed; logs in $B" >&2; tail -20 "$B"/*.log >&2; exit 1; }
  rm -rf "$B"
fi
echo "mpf_ros installed into $(pwd)/.venv"
