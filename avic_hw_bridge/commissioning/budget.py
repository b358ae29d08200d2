"""The CAN bus budget of the bridge's cycle: frames, worst-case bits, load and the highest rate (pure).

Frame length (classic CAN 2.0A, 11-bit identifier, s data bytes), worst-case bit stuffing and
the 3-bit interframe space included:

    bits(s) = g + 8 s + 13 + floor((g + 8 s - 1) / 4),   g = 34

(Davis, Burns, Bril, Lukkien, "Controller Area Network (CAN) schedulability analysis:
Refuted, revisited and revised", Real-Time Systems 35, 2007, section 3, after Tindell and
Burns 1994): the g + 8 s bits from the start of frame to the CRC are subject to stuffing, at
worst one stuff bit per 4 after the first; 13 bits (CRC delimiter, ACK, end of frame,
interframe space) are not. 8 data bytes: 135 bits; 6: 115; 1: 65; none (SYNC): 55.

What a cycle puts on the bus, by profile:
  epos4  per drive RPDO1 and TPDO1 every cycle, TPDO2 every `tpdo2_every`-th (drives.epos4.PDO_SET,
         the sizes of the bridge's object dictionary), one SYNC; the drives' and the master's
         heartbeats (1 byte) every `heartbeat_ms`
  myrio  per joint a setpoint and a feedback every cycle, a telemetry frame every 10th
         (docs/myrio_can_protocol.md: 8 bytes each)

Two conditions, both required:
  load      the mean bits per second on the wire, over the bit rate, at most 1 - margin. The
            default margin, 30 %, keeps room for what the frame count does not hold: the
            retransmission of a frame after a bus error (an error frame of up to 31 bits
            and the frame again: 166 bits, 17 % of a 1 ms period at 1 Mbit/s), EMCYs and
            SDO traffic (a check, a diagnostic tool) beside the cycle, and the phase jitter
            of a host-timed master whose frames do not go out at the instant it ticks.
  feedback  from the tick to the last feedback frame of the cycle (epos4: a frame already on
            the wire that the RPDOs wait for, the RPDOs, the SYNC, the TPDO1s; myrio: the same
            with setpoints and feedback), at most half the period: the rest is the control
            chain's (controller and IK answer before the next tick), which these frames
            do not measure.
The highest rate is the highest whose period is a whole number of ms (EPOS4's interpolation
period 0x60C2 is set in ms; the same rule for the myRIO) that meets both.
"""
from __future__ import annotations

import math

from canopen import objectdictionary as odlib

from avic_hw_bridge.drives.epos4 import PDO_SET, build_object_dictionary

G_STANDARD = 34           # bits subject to stuffing besides the data, 11-bit identifier
UNSTUFFED = 13            # CRC delimiter, ACK slot and delimiter, end of frame, interframe space
DEFAULT_MARGIN = 0.3
MYRIO_TELEMETRY_EVERY = 10       # docs/myrio_can_protocol.md
MAX_INTERPOLATION_MS = 255       # 0x60C2: a U8 of ms


def frame_bits(data_bytes: int) -> int:
    """Worst-case bits of a CAN 2.0A data frame with `data_bytes` (0..8) bytes (module docstring)."""
    if not 0 <= data_bytes <= 8:
        raise ValueError(f"a classic CAN frame has 0..8 data bytes, got {data_bytes}")
    stuffed = G_STANDARD + 8 * data_bytes
    return stuffed + UNSTUFFED + (stuffed - 1) // 4


def _pdo_bytes(kind: str, number: int) -> int:
    od = build_object_dictionary(1)
    objects = next(objs for k, n, objs in PDO_SET if (k, n) == (kind, number))
    return sum(odlib.ODVariable.STRUCT_TYPES[od[i].data_type].size for i, _ in objects)


def cycle_frames(profile: str, n: int, *, tpdo2_every: int = 4, heartbeat_ms: int = 50) -> list[dict]:
    """The frames of the bridge's cycle with `n` drives: name, data bytes, worst-case bits, how
    many per cycle (a fraction for those sent every few cycles), whether the cycle's feedback
    waits for it; heartbeats as `per_s` (per second) instead."""
    if profile == "epos4":
        rpdo, tpdo1, tpdo2 = _pdo_bytes("RPDO", 1), _pdo_bytes("TPDO", 1), _pdo_bytes("TPDO", 2)
        frames = [("RPDO1", rpdo, n, True), ("SYNC", 0, 1, True), ("TPDO1", tpdo1, n, True),
                  ("TPDO2", tpdo2, n / tpdo2_every, False)]
        out = [{"frame": f, "bytes": b, "bits": frame_bits(b), "per_cycle": c, "feedback": fb} for f, b, c, fb in frames]
        out.append({"frame": "heartbeat", "bytes": 1, "bits": frame_bits(1), "per_s": (n + 1) * 1000.0 / heartbeat_ms,
                    "feedback": False})
        return out
    if profile == "myrio":
        frames = [("setpoint", n, True), ("feedback", n, True), ("telemetry", n / MYRIO_TELEMETRY_EVERY, False)]
        return [{"frame": f, "bytes": 8, "bits": frame_bits(8), "per_cycle": c, "feedback": fb} for f, c, fb in frames]
    raise ValueError(f"unknown drive profile {profile!r}: epos4 or myrio")


def budget(profile: str, n: int, bitrate: int, rate_hz: float, *, margin: float = DEFAULT_MARGIN,
           tpdo2_every: int = 4, heartbeat_ms: int = 50) -> dict:
    """The bus budget of the bridge's cycle at `rate_hz` on a bus of `bitrate` bit/s (module
    docstring): the frames, load and feedback time, the highest rate, and `problems` (one line
    each, empty when the rate holds)."""
    frames = cycle_frames(profile, n, tpdo2_every=tpdo2_every, heartbeat_ms=heartbeat_ms)
    cycle_bits = sum(f["bits"] * f.get("per_cycle", 0) for f in frames)
    bits_per_s = sum(f["bits"] * f.get("per_s", 0) for f in frames)
    feedback_bits = frame_bits(8) + sum(f["bits"] * f["per_cycle"] for f in frames if f["feedback"])
    period_s = 1.0 / rate_hz
    load = (cycle_bits * rate_hz + bits_per_s) / bitrate
    feedback_s = feedback_bits / bitrate
    room = (1.0 - margin) * bitrate - bits_per_s
    shortest = max(cycle_bits / room if room > 0 else math.inf, 2 * feedback_s)
    ms = math.ceil(round(shortest * 1000, 9))
    out = {"profile": profile, "drives": n, "bitrate": bitrate, "rate_hz": rate_hz, "period_ms": period_s * 1000,
           "margin": margin, "frame_bits": "34 + 8 s + 13 + floor((34 + 8 s - 1) / 4), s data bytes (Davis et al. 2007)",
           "frames": frames, "bits_per_cycle": round(cycle_bits, 2), "bits_per_s_besides": round(bits_per_s, 2),
           "load": round(load, 4), "feedback_ms": round(feedback_s * 1000, 4),
           "max_rate_hz": 1000.0 / ms if ms <= MAX_INTERPOLATION_MS else None, "problems": []}
    problems = out["problems"]
    why = []
    if load > 1.0 - margin:
        why.append(f"load {load:.0%} of {bitrate} bit/s, above {1 - margin:.0%} (margin {margin:.0%})")
    if feedback_s > period_s / 2:
        why.append(f"the feedback is in {feedback_s * 1e3:.3f} ms after the tick, more than half the "
                   f"{period_s * 1e3:g} ms period (the rest is the control chain's)")
    if why:
        best = f"the highest rate that holds is {out['max_rate_hz']:g} Hz" if out["max_rate_hz"] else "no rate holds"
        problems.append(f"{rate_hz:g} Hz: the bus cannot carry it: {'; '.join(why)}; {best}")
    if profile == "epos4" and not _whole_ms(period_s):
        problems.append(f"{rate_hz:g} Hz: EPOS4's interpolation period 0x60C2 is a whole number of ms "
                        f"(1..{MAX_INTERPOLATION_MS}): servo_bridge refuses a period of {period_s * 1e3:g} ms")
    out["ok"] = not problems
    return out


def _whole_ms(period_s: float) -> bool:
    ms = period_s * 1000
    return abs(ms - round(ms)) < 1e-9 and 1 <= round(ms) <= MAX_INTERPOLATION_MS
