"""Host-side checks of `make docker-test` (docker/docker_test.sh): a bag folder written by a container is a
readable rosbag2 bag (metadata.yaml and its .mcap, by two independent readers) whose run equals the
in-process core (sim_bridge's batch run_one) with the same policies and seed, step for step.

    .venv/bin/python docker/check_run.py BAGDIR --seed 7 [--lkv sdp --lcv sdp] [--rc N]

Prints one line saying what was checked; exits 1 with the reason when a check fails.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import yaml

TOL = 1e-9
# run_scenario.sh's exit status per end reason
EXIT_CODE = {"completed": 0, "collision": 10, "timeout": 11, "off_road": 12}


class Failed(Exception):
    pass


def check(ok: bool, what: str) -> None:
    if not ok:
        raise Failed(what)


def odometry_state(m) -> tuple[float, float, float, float]:
    """x, y and the map-frame velocity of a nav_msgs/Odometry (twist is in the body frame)."""
    q = m.pose.pose.orientation
    yaw = 2.0 * math.atan2(q.z, q.w)
    c, s = math.cos(yaw), math.sin(yaw)
    u, v = m.twist.twist.linear.x, m.twist.twist.linear.y
    return m.pose.pose.position.x, m.pose.pose.position.y, c * u - s * v, s * u + c * v


def read_odometry(bag: Path, dt_ns: int) -> tuple[dict[str, dict[int, tuple]], dict[str, int]]:
    """Both vehicles' odometry by step (from header stamps) with rosbags, and the message counts per topic
    with the mcap reader (an independent reader of the same file)."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    from rosbags.highlevel import AnyReader

    odom: dict[str, dict[int, tuple]] = {"lkv": {}, "lcv": {}}
    with AnyReader([bag]) as reader:
        conns = [c for c in reader.connections if c.topic in ("/lkv/odom", "/lcv/odom")]
        for conn, _t, raw in reader.messages(connections=conns):
            m = reader.deserialize(raw, conn.msgtype)
            k, rem = divmod(m.header.stamp.sec * 10**9 + m.header.stamp.nanosec, dt_ns)
            check(rem == 0, f"{conn.topic}: stamp not on the step grid")
            odom[conn.topic.split("/")[1]].setdefault(k, odometry_state(m))
    mcaps = sorted(bag.glob("*.mcap"))
    check(len(mcaps) == 1, f"{bag}: expected one .mcap, found {len(mcaps)}")
    counts: dict[str, int] = {}
    with open(mcaps[0], "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        check(reader.get_header().profile == "ros2", "the .mcap's profile is not ros2")
        for _schema, channel, _msg, decoded in reader.iter_decoded_messages():
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
            if channel.topic.endswith("/odom"):
                decoded.pose.pose.position.x  # noqa: B018 - decodes
    return odom, counts


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("bag", type=Path)
    ap.add_argument("--seed", type=int, required=True)
    ap.add_argument("--lkv", default="sdp")
    ap.add_argument("--lcv", default="sdp")
    ap.add_argument("--rc", type=int, help="run_scenario.sh's exit status, checked against the core's end")
    a = ap.parse_args(argv)

    from sim_bridge.core.scenario import ScenarioConfig
    from sim_bridge.evaluation.batch import run_one

    try:
        bag = a.bag
        check((bag / "metadata.yaml").is_file(), f"{bag}: no metadata.yaml")
        meta = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
        check(meta["storage_identifier"] == "mcap", "metadata.yaml: storage is not mcap")
        check((bag / "summary.json").is_file(), f"{bag}: no summary.json")
        summary = json.loads((bag / "summary.json").read_text())
        cfg = ScenarioConfig()
        direct = run_one(a.lkv, a.lcv, a.seed, cfg, keep_trace=True)
        n = direct["steps"]
        check(summary["end_reason"] == direct["end_reason"],
              f"end_reason {summary['end_reason']} (container) != {direct['end_reason']} (core)")
        check(summary["steps"] == n, f"steps {summary['steps']} (container) != {n} (core)")
        if a.rc is not None:
            want = EXIT_CODE.get(direct["end_reason"])
            check(want is not None, f"the core ended with {direct['end_reason']!r}, whose exit status this check "
                  "does not know")
            check(a.rc == want, f"run_scenario.sh exited {a.rc}, expected {want} ({direct['end_reason']})")
        worst = 0.0
        for role in ("lkv", "lcv"):
            for f in ("x", "y", "vx", "vy"):
                d = abs(summary["final"][role][f] - direct["final"][role][f])
                check(d <= TOL, f"final {role}.{f} differs from the core by {d:.3g}")
                worst = max(worst, d)
        for key, v in direct["metrics"].items():
            got = summary["metrics"][key]
            check((got is None and v is None) or abs(got - v) <= TOL, f"metric {key}: {got} != {v} (core)")
        dt_ns = round(cfg.dt * 1e9)
        odom, counts = read_odometry(bag, dt_ns)
        tr = direct["trace"]
        for role in ("lkv", "lcv"):
            check(counts.get(f"/{role}/odom", 0) >= n, f"/{role}/odom: {counts.get(f'/{role}/odom', 0)} messages "
                  f"in the .mcap, fewer than the run's {n} steps")
            missing = sorted(set(range(n)) - set(odom[role]))
            check(not missing, f"/{role}/odom: no message for steps {missing[:5]}...")
            for k in range(n):
                want = (tr[role]["x"][k], tr[role]["y"][k], tr[role]["vx"][k], tr[role]["vy"][k])
                d = max(abs(g - w) for g, w in zip(odom[role][k], want))
                check(d <= TOL, f"/{role}/odom step {k} differs from the core by {d:.3g}")
                worst = max(worst, d)
    except Failed as e:
        print(f"check_run: {a.bag}: {e}", file=sys.stderr)
        return 1
    print(f"seed {a.seed} {a.lkv}/{a.lcv}: {direct['end_reason']} after {n} steps; bag readable (rosbags and mcap), "
          f"/lkv/odom and /lcv/odom at every step; equal to the in-process core (max |diff| {worst:.1e} <= {TOL:g})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
