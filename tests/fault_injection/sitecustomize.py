"""Fault injection for tests/test_faults.py, put first on PYTHONPATH: with LCS_CRASH_AT_START=NODE or
NODE:/NAMESPACE, that node raises in its constructor (a crash at start: an uncaught exception, exit 1).
With LCS_CRASH_MARK=FILE it first writes the moment of the crash there (Unix time, s): the test's bounds
count from the fault, not from the launch.  With LCS_HANG_AT_END=NODE, that node's destruction hangs (below)."""
import os
import sys
import time

_name, _, _ns = os.environ.get("LCS_CRASH_AT_START", "").partition(":")
if _name and any(a.endswith(f"/{_name}") or a == _name for a in sys.argv[:1]) and (not _ns or f"__ns:={_ns}" in sys.argv):
    import rclpy.node

    _init = rclpy.node.Node.__init__

    def _crash(self, node_name, *args, **kwargs):
        _init(self, node_name, *args, **kwargs)
        if os.environ.get("LCS_CRASH_MARK"):
            with open(os.environ["LCS_CRASH_MARK"], "w") as f:
                f.write(repr(time.time()))
        raise RuntimeError(f"injected crash at start of {node_name}")

    rclpy.node.Node.__init__ = _crash

# With LCS_HANG_AT_END=NODE, that node's destruction first holds the GIL in a C call for 10 min: what Fast DDS 2.14
# can do while it deletes the DDS participant (a spin in DomainParticipant::set_listener, eProsima/Fast-DDS#6513).
_hang = os.environ.get("LCS_HANG_AT_END", "")
if _hang and any(a.endswith(f"/{_hang}") or a == _hang for a in sys.argv[:1]):
    import ctypes

    import rclpy.node

    _destroy = rclpy.node.Node.destroy_node

    def _hung(self):
        ctypes.PyDLL("libc.so.6").sleep(600)  # a PyDLL call keeps the GIL
        _destroy(self)

    rclpy.node.Node.destroy_node = _hung
