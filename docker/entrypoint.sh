#!/usr/bin/env bash
# Container entry point: the ROS 2 environment (where installed) and this project's workspace, then
# the command.  ROS_DOMAIN_ID comes from the container's environment (compose.yaml sets it).
set -e
if [ -f /opt/ros/jazzy/setup.bash ]; then
  # shellcheck disable=SC1091
  source /opt/ros/jazzy/setup.bash
  # shellcheck disable=SC1091
  [ -f /opt/lane_change_sim/ros2_ws/install/setup.bash ] && source /opt/lane_change_sim/ros2_ws/install/setup.bash
fi
exec "$@"
