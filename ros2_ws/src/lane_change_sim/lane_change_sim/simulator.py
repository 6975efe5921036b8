"""simulator: one driving simulator in one process: a vehicle's dynamics and its decision-maker, as each of the
paper's two simulators hosts its car and its driver.  ``simulator idm --ros-args -r __ns:=/lkv -p ...``.

The two nodes are those that ``vehicle_dynamics`` and ``{sdp,idm,gt,peer}_driver`` run one per process, with the
same names, topics and parameters (the command line's parameters go to both: each declares its own), spun by
one executor (ROS 2's composition, for a Python node suite).  What changes is the delivery between them: the
vehicle's state to its driver and the driver's command to its vehicle stay in the process (Fast DDS delivers
within a process without its shared-memory transport or another process's wake-up), and on two cores there
are two processes fewer in a run.  What it costs: a crash of either node ends both, and the run's fault names
the process.  The process ends once both nodes have (each on the run's end, or a stopped clock), with the first
of their codes that is not 0.
"""
from __future__ import annotations

import sys
from typing import Callable

from rclpy.utilities import remove_ros_args

from sim_bridge.core.drivers import load_gt_kernels

from .common import EXIT_CODES, end_process, run
from .drivers import DriverNode, GtDriverNode, IdmDriverNode, PeerDriverNode, SdpDriverNode, _load_sdp_code
from .vehicle_dynamics import VehicleDynamics

#: driver kind -> its node class and what it loads before joining the domain (as its own executable does)
DRIVERS: dict[str, tuple[type[DriverNode], Callable[[], None] | None]] = {
    "sdp": (SdpDriverNode, _load_sdp_code),
    "idm": (IdmDriverNode, None),
    "gt": (GtDriverNode, load_gt_kernels),
    "peer": (PeerDriverNode, None),
}


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv if argv is None else argv
    kinds = remove_ros_args(argv)[1:]
    if len(kinds) != 1 or kinds[0] not in DRIVERS:
        print(f"error: simulator takes one driver kind ({', '.join(DRIVERS)}) before --ros-args, got {kinds}",
              file=sys.stderr)
        end_process(EXIT_CODES["error"])
    driver_class, before = DRIVERS[kinds[0]]

    def make() -> tuple[VehicleDynamics, DriverNode]:
        vehicle = VehicleDynamics()
        try:
            return vehicle, driver_class()
        except BaseException:
            vehicle.destroy_node()
            raise

    return run(make, argv, before_joining=before)


if __name__ == "__main__":
    raise SystemExit(main())
