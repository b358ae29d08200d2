"""CPU to read one cycle's datagram off the emulated CAN bus and hand its frames to canopen,
both ways side by side in one run.

    .venv/bin/python bench/bench_can_receive.py [--datagrams 20000] [--rounds 5]

A datagram of the three TPDO1s and a SYNC (what a master or an emulator reads each cycle at
1 kHz), sent from one avic_udp bus and read by another whose canopen Network has a subscriber
on each id, alternating within each round:
  listeners   drives.base.Reception without on_data: python-can's recv() (a can.Message a
              frame) and the listeners (canopen's MessageListener -> Network.notify), the way a
              python-can Notifier reads;
  on_data     Reception with on_data=Network.notify: udp_can.receive (the data frames as
              tuples, no can.Message), as the EPOS4 master and emulator read now.
Thread CPU per datagram (time.thread_time), the best round of each; exit 0 whatever the numbers.
"""
from __future__ import annotations

import argparse
import socket
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import canopen  # noqa: E402

from avic_hw_bridge.drives.base import Reception  # noqa: E402
from avic_hw_bridge.udp_can import FRAME, UdpCanBus  # noqa: E402

GROUP = "ff11:7079:7468:6f6e:6465:6d6f:6d63:7262"
COB_IDS = (0x181, 0x182, 0x183)
BATCH = 100          # datagrams queued, then read: the socket buffer holds them


def per_datagram_us(sender: UdpCanBus, reception: Reception, datagram: bytes, count: int) -> float:
    cpu = 0.0
    for _ in range(count // BATCH):
        for _ in range(BATCH):
            sender._multicast.send(datagram)
        t0 = time.thread_time()
        while reception.read_once(0.0):
            pass
        cpu += time.thread_time() - t0
    return cpu / (count // BATCH * BATCH) * 1e6


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--datagrams", type=int, default=20000, help="datagrams per arm and round")
    p.add_argument("--rounds", type=int, default=5)
    args = p.parse_args(argv)
    if args.datagrams < BATCH or args.rounds < 1:
        p.error(f"--datagrams >= {BATCH}, --rounds >= 1")
    with socket.socket(socket.AF_INET6, socket.SOCK_DGRAM) as s:
        s.bind(("::1", 0))
        port = s.getsockname()[1]
    sender, reader = UdpCanBus(GROUP, port=port), UdpCanBus(GROUP, port=port)
    try:
        network = canopen.Network(reader)
        got = [0]
        for cob_id in (*COB_IDS, 0x80):
            network.subscribe(cob_id, lambda can_id, data, timestamp: got.__setitem__(0, got[0] + 1))
        arms = {"listeners": Reception(network, reader, network.listeners),
                "on_data": Reception(network, reader, network.listeners, on_data=network.notify)}
        datagram = sender._tag + b"".join(FRAME.pack(i, 0, 6, 6) + bytes(6) for i in COB_IDS) + FRAME.pack(0x80, 0, 0, 0)
        best = {name: float("inf") for name in arms}
        for _ in range(args.rounds):
            for name, reception in arms.items():
                best[name] = min(best[name], per_datagram_us(sender, reception, datagram, args.datagrams))
        frames = 4 * args.datagrams * args.rounds * len(arms)
        print(f"one datagram of 3 TPDO1s + SYNC read and handed to canopen ({args.rounds} rounds of "
              f"{args.datagrams}, {got[0]} of {frames} frames delivered)")
        for name, us in best.items():
            print(f"  {name:10s} {us:6.1f} us CPU a datagram (best round)   {us / best['listeners']:.2f}x")
    finally:
        sender.shutdown()
        reader.shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
