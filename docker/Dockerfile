# Images for the networked lane-change simulator (see the README, "Docker").
#
#   docker build -f docker/Dockerfile -t lane-change-sim:jazzy .              # target ros (default)
#   docker build -f docker/Dockerfile --target pip -t lane-change-sim:pip .   # plain Python + PyPI ROS wheels
#
# Both hold the project and the default SDP policies (solved at build time, about a minute), so that
# every container starts its nodes at once.  `make docker-test` builds and runs the pip image (from a
# local Debian base: docker/docker_test.sh); the ros image is linted only.
#
# Base images are build arguments (defaults: the official images):
#   --build-arg PIP_BASE=IMAGE   any Debian-like image whose `python` and `pip` are CPython >= 3.11
#   --build-arg ROS_BASE=IMAGE   a ROS 2 Jazzy image (/opt/ros/jazzy)
# Behind a TLS-intercepting proxy, give pip its CA bundle as a BuildKit secret (used, never stored):
#   DOCKER_BUILDKIT=1 docker build --secret id=pip_ca,src=/path/to/ca-bundle.crt ...
ARG PIP_BASE=python:3.11-slim
ARG ROS_BASE=ros:jazzy-ros-base

# ---- source: the project files both images install ----------------------------------------------
FROM scratch AS source
COPY pyproject.toml README.md /src/
COPY policy_tools /src/policy_tools
COPY sim_bridge /src/sim_bridge
COPY lane_change_cli /src/lane_change_cli
COPY ros2_ws/src /src/ros2_ws/src
COPY ros2_ws/launch /src/ros2_ws/launch
COPY docker/entrypoint.sh /entrypoint.sh

# ---- pip: python:3.11-slim with ROS 2 Jazzy's rclpy and messages from PyPI --------------------------
FROM ${PIP_BASE} AS pip
# LANE_CHANGE_CACHE: the policies solved and the kernels compiled at build time, for any user of the image
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1 LANE_CHANGE_CACHE=/var/cache/lane_change_sim \
    ROS_AUTOMATIC_DISCOVERY_RANGE=SUBNET
# Debian packages unpinned on purpose: the base image is pinned by its tag, and pinned apt versions break
# the build as soon as the archive moves on.
# hadolint ignore=DL3008
RUN apt-get update \
    && apt-get install -y --no-install-recommends tmux iproute2 \
    && rm -rf /var/lib/apt/lists/*
COPY --from=source /entrypoint.sh /entrypoint.sh
WORKDIR /opt/lane_change_sim
# the dependencies first (pyproject.toml's, with the ros extra), a layer that a change of the code keeps;
# pip_ca (an optional secret): the CA bundle of a TLS-intercepting proxy, for the step that uses it only
COPY --from=source /src/pyproject.toml ./
RUN --mount=type=secret,id=pip_ca \
    if [ -s /run/secrets/pip_ca ]; then export PIP_CERT=/run/secrets/pip_ca; fi \
    && python -c "import tomllib; p = tomllib.load(open('pyproject.toml', 'rb'))['project']; \
print(*p['dependencies'], *p['optional-dependencies']['ros'], sep=chr(10))" >/tmp/requirements.txt \
    && pip install --no-cache-dir -r /tmp/requirements.txt && rm /tmp/requirements.txt
COPY --from=source /src ./
RUN --mount=type=secret,id=pip_ca \
    if [ -s /run/secrets/pip_ca ]; then export PIP_CERT=/run/secrets/pip_ca; fi \
    && pip install --no-cache-dir --no-deps -e . \
    && policy-tools prepare --quiet
ENTRYPOINT ["/entrypoint.sh"]
CMD ["ros2_ws/launch/run_scenario.sh", "--help"]

# ---- ros: the official ROS 2 Jazzy image; `ros2 run lane_change_sim <executable>` works ----------------
FROM ${ROS_BASE} AS ros
SHELL ["/bin/bash", "-o", "pipefail", "-c"]
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1 PIP_BREAK_SYSTEM_PACKAGES=1 \
    LANE_CHANGE_CACHE=/var/cache/lane_change_sim ROS_AUTOMATIC_DISCOVERY_RANGE=SUBNET
# hadolint ignore=DL3008
RUN apt-get update \
    && apt-get install -y --no-install-recommends python3-pip tmux iproute2 \
    && rm -rf /var/lib/apt/lists/*
COPY --from=source /entrypoint.sh /entrypoint.sh
WORKDIR /opt/lane_change_sim
# the core (policy_tools, sim_bridge, lane_change_cli) into the system Python that ROS uses; rclpy comes from /opt/ros.
# Its dependencies first, a layer that a change of the code keeps.
COPY --from=source /src/pyproject.toml ./
RUN --mount=type=secret,id=pip_ca \
    if [ -s /run/secrets/pip_ca ]; then export PIP_CERT=/run/secrets/pip_ca; fi \
    && python3 -c "import tomllib; p = tomllib.load(open('pyproject.toml', 'rb'))['project']; \
print(*p['dependencies'], sep=chr(10))" >/tmp/requirements.txt \
    && pip install --no-cache-dir --ignore-installed -r /tmp/requirements.txt && rm /tmp/requirements.txt
COPY --from=source /src ./
RUN --mount=type=secret,id=pip_ca \
    if [ -s /run/secrets/pip_ca ]; then export PIP_CERT=/run/secrets/pip_ca; fi \
    && pip install --no-cache-dir --ignore-installed --no-deps -e . \
    && policy-tools prepare --quiet
WORKDIR /opt/lane_change_sim/ros2_ws
RUN . /opt/ros/jazzy/setup.bash && colcon build --event-handlers console_direct-
WORKDIR /opt/lane_change_sim
ENTRYPOINT ["/entrypoint.sh"]
CMD ["ros2_ws/launch/run_scenario.sh", "--help"]
