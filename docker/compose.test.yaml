# Test-only override for `make docker-test` (docker/docker_test.sh): the pip image built by the test, a
# bag folder of the test's own, a ROS domain of the run's own, and a private network whose subnet lies in
# a documentation range (198.51.100.0/24), internal (no route out), instead of Docker's defaults.
#
#   LCS_IMAGE=... LCS_BAGS=/abs/dir LCS_DOMAIN=123 \
#     docker-compose -f docker/compose.yaml -f docker/compose.test.yaml --profile sdp up -d --no-build
x-test: &test
  image: ${LCS_IMAGE:?LCS_IMAGE is the image to run}
  environment:
    ROS_DOMAIN_ID: "${LCS_DOMAIN:?LCS_DOMAIN is the run's ROS_DOMAIN_ID}"
    ROS_AUTOMATIC_DISCOVERY_RANGE: SUBNET
  volumes:
    - ${LCS_BAGS:?LCS_BAGS is the host folder for the bags}:/opt/lane_change_sim/bags
  shm_size: 256m

services:
  core:
    <<: *test
  lkv_host:
    <<: *test
  lcv_host:
    <<: *test

networks:
  sim:
    driver: bridge
    internal: true
    ipam:
      driver: default
      config:
        - subnet: ${LCS_SUBNET:-198.51.100.192/27}
