# Images for the networked lane-change simulator (see the README, "Docker").
#
#   docker build -f docker/Dockerfile -t lane-change-sim:jazzy .              # target ros (default)
#   docker build -f docker/Dockerfile --target pip -t lane-change-sim:pip .   # plain Python + PyPI ROS wheels
#
# Both hold the project and the default SDP policies (solved at build time, about a minute), so that
# every container starts its nodes at once.  Not built by this repository's CI (no Docker engine there).

# ---- source: the project files both images install ----------------------------------------------
FROM scratch AS source
COPY pyproject.toml README.md /src/
COPY policy_tools /src/policy_tools
COPY sim_bridge /src/sim_bridge
COPY ros2_ws/src /src/ros2_ws/src
COPY ros2_ws/launch /src/ros2_ws/launch
COPY docker/entrypoint.sh /entrypoint.sh

# ---- pip: python:3.11-slim with ROS 2 Jazzy's rclpy and messages from PyPI --------------------------
FROM python:3.11-slim AS pip
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1 LANE_CHANGE_CACHE=/var/cache/lane_change_sim \
    NUMBA_CACHE_DIR=/var/cache/numba ROS_AUTOMATIC_DISCOVERY_RANGE=SUBNET
# Debian packages unpinned on purpose: the base image is pinned by its tag, and pinned apt versions break
# the build as soon as the archive moves on.
# hadolint ignore=DL3008
RUN apt-get update \
    && apt-get install -y --no-install-recommends tmux iproute2 \
    && rm -rf /var/lib/apt/lists/*
WORKDIR /opt/lane_change_sim
COPY --from=source /src ./
COPY --from=source /entrypoint.sh /entrypoint.sh
RUN pip install --no-cache-dir -e ".[ros]" \
    && python -c "from policy_tools.defaults import default_policy as p; p('lkv'); p('lcv')"
ENTRYPOINT ["/entrypoint.sh"]
CMD ["ros2_ws/launch/run_scenario.sh", "--help"]

# ---- ros: the official ROS 2 Jazzy image; `ros2 run lane_change_sim <executable>` works ----------------
FROM ros:jazzy-ros-base AS ros
SHELL ["/bin/bash", "-o", "pipefail", "-c"]
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1 PIP_BREAK_SYSTEM_PACKAGES=1 \
    LANE_CHANGE_CACHE=/var/cache/lane_change_sim NUMBA_CACHE_DIR=/var/cache/numba \
    ROS_AUTOMATIC_DISCOVERY_RANGE=SUBNET
# hadolint ignore=DL3008
RUN apt-get update \
    && apt-get install -y --no-install-recommends python3-pip tmux iproute2 \
    && rm -rf /var/lib/apt/lists/*
WORKDIR /opt/lane_change_sim
COPY --from=source /src ./
COPY --from=source /entrypoint.sh /entrypoint.sh
# the core (policy_tools, sim_bridge) into the system Python that ROS uses; rclpy comes from /opt/ros
RUN pip install --no-cache-dir --ignore-installed -e . \
    && python3 -c "from policy_tools.defaults import default_policy as p; p('lkv'); p('lcv')"
WORKDIR /opt/lane_change_sim/ros2_ws
RUN . /opt/ros/jazzy/setup.bash && colcon build --event-handlers console_direct-
WORKDIR /opt/lane_change_sim
ENTRYPOINT ["/entrypoint.sh"]
CMD ["ros2_ws/launch/run_scenario.sh", "--help"]
