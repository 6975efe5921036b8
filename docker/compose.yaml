# The paper's set-up as containers: one host per vehicle (its dynamics and its decision-maker), the
# clock + supervisor + MCAP recorder on a third, all on one network and one ROS_DOMAIN_ID.  The bag
# lands in ../bags (mounted).  See the README, "Docker".
#
#   docker compose -f docker/compose.yaml --profile sdp up            # SDP LKV vs SDP LCV
#   docker compose -f docker/compose.yaml --profile human up -d core_human lkv_host
#   docker compose -f docker/compose.yaml --profile human run --rm lcv_human   # you drive the LCV here
name: lane-change-sim

x-sim: &sim
  image: lane-change-sim:jazzy
  build:
    context: ..
    dockerfile: docker/Dockerfile
    target: ros
  environment:
    ROS_DOMAIN_ID: "42"
    ROS_AUTOMATIC_DISCOVERY_RANGE: SUBNET
  networks: [sim]
  volumes:
    - ../bags:/opt/lane_change_sim/bags
  working_dir: /opt/lane_change_sim

services:
  core:  # clock, supervisor and the recorder writing the bag to bags/sdp-sdp-7-<date>-<time>/
    <<: *sim
    profiles: [sdp]
    command: ["ros2_ws/launch/run_scenario.sh", "--only", "core", "--network", "--seed", "7", "--start-delay", "5"]
  lkv_host:  # the LKV: vehicle_dynamics and sdp_driver
    <<: *sim
    profiles: [sdp, human]
    command: ["ros2_ws/launch/run_scenario.sh", "--only", "lkv", "--network", "--seed", "7", "--out", "/tmp/host-logs"]
  lcv_host:  # the LCV: vehicle_dynamics and sdp_driver
    <<: *sim
    profiles: [sdp]
    command: ["ros2_ws/launch/run_scenario.sh", "--only", "lcv", "--network", "--seed", "7", "--out", "/tmp/host-logs"]

  core_human:  # the clock in real time, waiting for a person to drive the LCV
    <<: *sim
    profiles: [human]
    command: ["ros2_ws/launch/run_scenario.sh", "--only", "core", "--network", "--lcv", "human", "--seed", "7",
              "--start-delay", "5"]
  lcv_human:  # the LCV driven from the keyboard: teleop_keyboard on this container's terminal
    <<: *sim
    profiles: [human]
    stdin_open: true
    tty: true
    command: ["ros2_ws/launch/run_scenario.sh", "--only", "lcv", "--network", "--lcv", "human", "--seed", "7",
              "--out", "/tmp/host-logs"]

networks:
  sim: {}
