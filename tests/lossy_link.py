"""A lossy, slow link for the two-namespace test, where `tc netem` is not available.

This machine's kernel has no netem qdisc (``tc qdisc add ... netem`` says "Specified qdisc kind is
unknown"; nor fq, which could delay by departure time), but it has NFQUEUE.  So an iptables rule in a
network namespace hands every IP packet leaving the veth to a netfilter queue, and this program, run in
that namespace, gives each packet its verdict: drop it with probability ``--loss`` (decided on arrival,
like netem's ``loss``), else accept it ``--delay`` seconds after it was queued (a FIFO, so the order is
kept, like netem's constant ``delay``).  Applied on both ends of the veth, that is
``tc qdisc add dev DEV root netem delay 20ms loss 10%`` on both (ARP aside: iptables sees IP only).

The queue is bound without ``--queue-bypass``: while no program serves it, the link drops everything,
so a test cannot silently run on a clean link.  On SIGTERM it prints its counters as JSON
(``{"packets": ..., "dropped": ...}``) to ``--stats`` and exits.

Pure Python, netlink nfnetlink_queue protocol (linux/netfilter/nfnetlink_queue.h), no library needed.

    ip netns exec NS iptables -A OUTPUT -o DEV -j NFQUEUE --queue-num 0
    ip netns exec NS python tests/lossy_link.py --queue 0 --delay 0.02 --loss 0.1 --stats out.json
"""
from __future__ import annotations

import argparse
import collections
import json
import random
import select
import signal
import socket
import struct
import sys
import time

NETLINK_NETFILTER = 12
NFNL_SUBSYS_QUEUE = 3
NFQNL_MSG_PACKET, NFQNL_MSG_VERDICT, NFQNL_MSG_CONFIG = 0, 1, 2
NFQA_CFG_CMD, NFQA_CFG_PARAMS, NFQA_CFG_QUEUE_MAXLEN = 1, 2, 3
NFQNL_CFG_CMD_BIND = 1
NFQNL_COPY_META = 1
NFQA_PACKET_HDR, NFQA_VERDICT_HDR = 1, 2
NF_DROP, NF_ACCEPT = 0, 1
NLM_F_REQUEST, NLM_F_ACK = 1, 4
NLMSG_ERROR = 2


def _attr(kind: int, payload: bytes) -> bytes:
    a = struct.pack("=HH", 4 + len(payload), kind) + payload
    return a + b"\0" * (-len(a) % 4)


def _msg(msg: int, queue: int, attrs: bytes, flags: int = NLM_F_REQUEST, seq: int = 0) -> bytes:
    body = struct.pack("=BBH", socket.AF_UNSPEC, 0, socket.htons(queue)) + attrs
    return struct.pack("=IHHII", 16 + len(body), (NFNL_SUBSYS_QUEUE << 8) | msg, flags, seq, 0) + body


class Queue:
    def __init__(self, queue: int) -> None:
        self.queue = queue
        self.sock = socket.socket(socket.AF_NETLINK, socket.SOCK_RAW, NETLINK_NETFILTER)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
        self.sock.bind((0, 0))
        self._config(_attr(NFQA_CFG_CMD, struct.pack("!BxH", NFQNL_CFG_CMD_BIND, 0)), 1)
        self._config(_attr(NFQA_CFG_PARAMS, struct.pack("!IB", 0, NFQNL_COPY_META))
                     + _attr(NFQA_CFG_QUEUE_MAXLEN, struct.pack("!I", 8192)), 2)

    def _config(self, attrs: bytes, seq: int) -> None:
        self.sock.send(_msg(NFQNL_MSG_CONFIG, self.queue, attrs, NLM_F_REQUEST | NLM_F_ACK, seq))
        data = self.sock.recv(65536)
        length, kind = struct.unpack_from("=IH", data)
        if kind == NLMSG_ERROR:
            (err,) = struct.unpack_from("=i", data, 16)
            if err:
                raise OSError(-err, f"nfnetlink_queue configuration of queue {self.queue} refused")

    def packets(self) -> list[int]:
        """The ids of the packets that arrived (blocks until the socket is readable)."""
        data = self.sock.recv(1 << 20)
        ids, off = [], 0
        while off + 16 <= len(data):
            length, kind = struct.unpack_from("=IH", data, off)
            if length < 16:
                break
            if kind == (NFNL_SUBSYS_QUEUE << 8) | NFQNL_MSG_PACKET:
                a = off + 20
                while a + 4 <= off + length:
                    alen, atype = struct.unpack_from("=HH", data, a)
                    if alen < 4:
                        break
                    if atype & 0x7FFF == NFQA_PACKET_HDR:
                        ids.append(struct.unpack_from("!I", data, a + 4)[0])
                    a += (alen + 3) & ~3
            off += (length + 3) & ~3
        return ids

    def verdict(self, pid: int, verdict: int) -> None:
        self.sock.send(_msg(NFQNL_MSG_VERDICT, self.queue, _attr(NFQA_VERDICT_HDR, struct.pack("!II", verdict, pid))))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--queue", type=int, default=0)
    p.add_argument("--delay", type=float, default=0.02, help="s each accepted packet is held")
    p.add_argument("--loss", type=float, default=0.1, help="probability a packet is dropped")
    p.add_argument("--seed", type=int, default=None)
    p.add_argument("--stats", default="", help="write the counters here (JSON) at exit")
    p.add_argument("--ready", default="", help="create this file once the queue is bound")
    a = p.parse_args(argv)
    q = Queue(a.queue)
    rng = random.Random(a.seed)
    held: collections.deque[tuple[float, int]] = collections.deque()
    stats = {"packets": 0, "dropped": 0, "delay_s": a.delay, "loss": a.loss}
    stop = []
    signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
    signal.signal(signal.SIGINT, lambda *_: stop.append(1))
    if a.ready:
        open(a.ready, "w").close()
    while not stop:
        now = time.monotonic()
        while held and held[0][0] <= now:
            q.verdict(held.popleft()[1], NF_ACCEPT)
        timeout = max(0.0, held[0][0] - now) if held else 0.2
        try:
            readable, _, _ = select.select([q.sock], [], [], timeout)
        except InterruptedError:
            continue
        if readable:
            now = time.monotonic()
            for pid in q.packets():
                stats["packets"] += 1
                if rng.random() < a.loss:
                    stats["dropped"] += 1
                    q.verdict(pid, NF_DROP)
                else:
                    held.append((now + a.delay, pid))
    for _, pid in held:
        q.verdict(pid, NF_ACCEPT)
    if a.stats:
        with open(a.stats, "w") as f:
            json.dump(stats, f)
    return 0


if __name__ == "__main__":
    sys.exit(main())
