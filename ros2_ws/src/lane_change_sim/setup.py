"""ament_python package: `colcon build` then `ros2 run lane_change_sim <executable>`.

The simulation core (policy_tools, sim_bridge) is the root project's Python package; install it
(`pip install -e .` at the repository root) in the environment the nodes run in.
"""
from glob import glob

from setuptools import setup

PACKAGE = "lane_change_sim"
EXECUTABLES = {
    "sim_clock": "sim_clock",
    "vehicle_dynamics": "vehicle_dynamics",
    "sdp_driver": "drivers:sdp_main",
    "idm_driver": "drivers:idm_main",
    "gt_driver": "drivers:gt_main",
    "peer_driver": "drivers:peer_main",
    "simulator": "simulator",
    "scenario_supervisor": "scenario_supervisor",
    "mcap_recorder": "mcap_recorder",
    "bag_player": "bag_player",
    "rerun_bridge": "rerun_bridge",
    "traffic_player": "traffic_player",
    "bag_tools": "sim_bridge.recording.cli:main",  # ROS-free, from the root project
    "teleop_keyboard": "teleop_keyboard",
    "teleop_joystick": "teleop_joystick",
    "joy_publisher": "joy_publisher",
}

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=[PACKAGE],
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/config", glob("config/*.yaml") + glob("config/*.xml")),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    maintainer="lane-change-sim maintainers",
    maintainer_email="maintainers@lane-change-sim.invalid",
    description="Networked two-vehicle lane-change simulator over DDS",
    license="BSD-3-Clause",
    entry_points={"console_scripts": [
        f"{name} = {target if '.' in target else PACKAGE + '.' + (target if ':' in target else target + ':main')}"
        for name, target in EXECUTABLES.items()
    ]},
)
