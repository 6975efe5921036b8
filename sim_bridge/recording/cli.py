"""bag_tools: look into, repair and convert the simulator's bags (no ROS install needed).

  bag_tools info BAG               topics, types, message counts, duration, metadata records
  bag_tools reindex BAG            complete a bag whose recorder was killed (like `ros2 bag reindex`)
  bag_tools to-rrd BAG [-o FILE]   the run as a Rerun recording (default BAG/run.rrd, FILE.rrd for a bare .mcap);
                                   --after MARK: load first, convert once MARK exists (a launcher's pre-start)

A file that is not a bag of this kind (empty, corrupt, another program's MCAP) is a one-line error (exit
2) and nothing is written or changed; a file that ends early (a killed recorder) is read up to its last
complete chunk.
"""
from __future__ import annotations

import argparse
import logging
import os
import signal
import sys
import time
from collections import Counter
from pathlib import Path

from policy_tools.checks import check_out_file
from policy_tools.data.bag import BagContents, read_bag
from policy_tools.data.tracks import DataError
from policy_tools.lifetime import die_with_parent


def _info(a: argparse.Namespace) -> int:
    contents = BagContents()
    msgs = list(read_bag(a.bag, None, contents))
    counts = Counter(m.topic for m in msgs)
    span = (msgs[-1].log_time - msgs[0].log_time) * 1e-9 if msgs else 0.0
    print(f"bag: {a.bag}\nfiles: {', '.join(f.name for f in contents.files)}\nmessages: {len(msgs)} over {span:.2f} s of "
          f"simulation time")
    for topic, msgtype in sorted(contents.topics.items()):
        print(f"  {topic:28s} {msgtype:40s} {counts[topic]:7d}")
    for name, values in sorted(contents.metadata.items()):
        if name != "rosbag2":
            print(f"metadata {name}: " + ", ".join(f"{k}={v}" for k, v in sorted(values.items())))
    for f, n in contents.truncated.items():
        print(f"warning: {f} ends early (not closed by its recorder); {n} messages read; `bag_tools reindex` completes it")
    for f, n in contents.unindexed.items():
        print(f"note: {f} was not closed by its recorder: it ends at the recorder's last flush ({n} messages), "
              "readable as it is but without a summary or index; `bag_tools reindex` adds them")
    return 0


def _reindex(a: argparse.Namespace) -> int:
    from .bag_writer import reindex

    contents = reindex(a.bag)
    print(f"reindexed {a.bag}: {sum(1 for _ in read_bag(a.bag))} messages; original kept as "
          f"{contents.files[0].name}.unindexed")
    return 0


def _to_rrd(a: argparse.Namespace) -> int:
    from .rerun_view import bag_to_rrd, load_converter

    bag = Path(a.bag)
    out = str(check_out_file(a.out or (bag / "run.rrd" if bag.is_dir() else bag.with_suffix(".rrd")), "--out"))
    loaded = load_converter()
    if a.after:
        _wait_for(Path(a.after))
    n = bag_to_rrd(a.bag, out, loaded=loaded)
    print(f"wrote {out} from {n} messages; open it with `rerun {out}` (or `rerun --serve-web {out}` for the web viewer)")
    return 0


def _wait_for(path: Path) -> None:
    """Wait until ``path`` exists; a converter started by run_scenario.sh ends with it (``LCS_LAUNCHER_PID``)."""
    launcher = os.environ.get("LCS_LAUNCHER_PID", "")
    if launcher.isdigit():
        die_with_parent(signal.SIGTERM, int(launcher))
    signal.signal(signal.SIGINT, signal.SIG_DFL)  # Ctrl-C on the run before its end: nothing to convert, no traceback
    print(f"bag_tools to-rrd: loaded; converting once {path} exists", flush=True)
    while not path.exists():
        time.sleep(0.02)


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="bag_tools", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--debug", action="store_true", help="show the Python traceback of an error")
    sub = p.add_subparsers(dest="cmd", required=True)
    for name, fn, text in (("info", _info, "what a bag holds"), ("reindex", _reindex, "complete a killed bag"),
                           ("to-rrd", _to_rrd, "convert to a Rerun recording")):
        s = sub.add_parser(name, help=text)
        s.add_argument("bag", help="bag folder (metadata.yaml + .mcap) or .mcap file")
        if name == "to-rrd":
            s.add_argument("-o", "--out", help="output .rrd (default BAG/run.rrd, or FILE.rrd beside a bare .mcap)")
            s.add_argument("--after", metavar="FILE", help="load the converter (2-3 s), then wait until FILE exists "
                           "before reading the bag: run_scenario.sh starts it beside the run")
        s.set_defaults(fn=fn)
    return p


def main(argv: list[str] | None = None) -> int:
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s: %(message)s")
    a = parser().parse_args(argv)
    try:
        return a.fn(a)
    except (DataError, ValueError, OSError, RuntimeError) as exc:  # RuntimeError: rerun's I/O errors
        if a.debug:
            raise
        print(f"bag_tools {a.cmd}: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
