#!/usr/bin/env bash
# Install ROS 1 (Noetic-era packages as Debian ships them, bookworm: ROS 1.16 core) for
# `offripp ros-node` and its tests (docs/deploy.md#deploy-with-ros). Idempotent: when every
# package is already installed it changes nothing and needs no network.
# Usage: bash scripts/install_ros.sh   (as root, or with sudo available)
set -euo pipefail
PACKAGES=(
  ros-core              # roscore, roslaunch, rosparam, rostopic, rosservice, rosnode, rosout
  rosbash               # rosrun, roscd
  python3-rospy
  python3-std-msgs python3-std-srvs python3-geometry-msgs python3-nav-msgs python3-sensor-msgs
)
missing=()
for package in "${PACKAGES[@]}"; do
  dpkg-query -W -f='${Status}' "$package" 2>/dev/null | grep -q 'install ok installed' || missing+=("$package")
done
if [ ${#missing[@]} -eq 0 ]; then
  echo "install_ros: ROS 1 packages already installed"
  exit 0
fi
if ! command -v apt-get >/dev/null; then
  echo "install_ros: needs apt-get (Debian 12 / Ubuntu with Debian's ROS packages); missing: ${missing[*]}" >&2
  exit 1
fi
SUDO=()
if [ "$(id -u)" -ne 0 ]; then
  command -v sudo >/dev/null || { echo "install_ros: run as root or install sudo" >&2; exit 1; }
  SUDO=(sudo)
fi
echo "install_ros: installing ${missing[*]}"
export DEBIAN_FRONTEND=noninteractive
"${SUDO[@]}" apt-get update -qq
"${SUDO[@]}" apt-get install -y -qq --no-install-recommends "${missing[@]}"
