"""The project's shipped recorded streams: made by our own encoders from our own simulated motion.

For every device kind: a clean capture and a corrupted variant (bit flips, garbage, truncation,
lost, duplicated and reordered datagrams), in the file format that kind's transport records:
raw serial bytes (.bin), a pcap of UDP datagrams (.pcap, Wireshark opens it), or a HID report
dump (.hidlog). `make streams` rewrites data/streams; the tests check the shipped files still
decode to what the generator makes.

``python -m sim.streams OUT_DIR`` (``make streams``) rewrites them.
"""
from __future__ import annotations

import random
from dataclasses import dataclass, field
from pathlib import Path

from devices.captures import write_hid_dump, write_pcap, write_serial
from devices.registry import KINDS, DeviceKind
from sim.segment_motion import generate_motion

DURATION_S = 4.0
MOTION_RATE_HZ = 240.0
SEED = 20221023  # fixed: the shipped files are reproducible
EXTENSION = {"serial": "bin", "udp": "pcap", "hid": "hidlog"}
# Where the simulated UDP devices send from and to (loopback, the kinds' default ports).
UDP_SOURCE_HOST = "127.0.0.1"
UDP_SOURCE_PORT = 50123
CAPTURE_START_NS = 1_666_483_200 * 1_000_000_000  # a fixed wall-clock start, so the files are reproducible


@dataclass(frozen=True)
class StreamSpec:
    kind: str
    options: dict = field(default_factory=dict)  # encode_motion options
    hid_product_id: int | None = None  # HID kinds: which of the kind's USB products the dump says it is


SHIPPED = (
    StreamSpec("xsens-mvn", {"rate_hz": 60.0}),
    StreamSpec("xbus", {}),
    StreamSpec("witmotion", {}),
    StreamSpec("bno08x-rvc", {}),
    StreamSpec("joycon", {"side": "right"}, hid_product_id=0x2007),
    StreamSpec("slimevr", {}),
)


def stream_path(out_dir: Path, kind: DeviceKind, corrupt: bool = False) -> Path:
    suffix = ".corrupt" if corrupt else ""
    return Path(out_dir) / f"{kind.name}{suffix}.{EXTENSION[kind.transport]}"


def encode_stream(spec: StreamSpec) -> list[tuple[int, bytes]]:
    kind = KINDS[spec.kind]
    motion = generate_motion(DURATION_S, MOTION_RATE_HZ)
    return kind.codec().encode_motion(motion, **spec.options)


def corrupt_units(units: list[tuple[int, bytes]], transport: str, rng: random.Random) -> list[tuple[int, bytes]]:
    """A damaged copy: what a bad cable, a lossy network or a flaky radio does to a stream."""
    out: list[tuple[int, bytes]] = []
    for t_ns, data in units:
        roll = rng.random()
        data = bytearray(data)
        if roll < 0.03 and data:  # bit flip
            i = rng.randrange(len(data))
            data[i] ^= 1 << rng.randrange(8)
        elif roll < 0.05 and len(data) > 2:  # truncated unit
            del data[rng.randrange(1, len(data)):]
        elif roll < 0.07:
            if transport == "serial":  # line noise between frames
                data[0:0] = bytes(rng.randrange(256) for _ in range(rng.randrange(1, 12)))
            else:  # a lost datagram / report
                continue
        out.append((t_ns, bytes(data)))
        if transport != "serial" and rng.random() < 0.01:  # duplicated datagram
            out.append((t_ns, bytes(data)))
    if transport == "udp":  # a few neighbours swapped: UDP does not keep order
        for _ in range(max(1, len(out) // 100)):
            i = rng.randrange(len(out) - 1)
            (ta, a), (tb, b) = out[i], out[i + 1]
            out[i], out[i + 1] = (ta, b), (tb, a)
    if out and transport == "serial":  # the capture ends mid-frame
        t_ns, data = out[-1]
        out[-1] = (t_ns, data[: max(1, len(data) // 2)])
    return out


def write_stream(path: Path, spec: StreamSpec, units: list[tuple[int, bytes]]) -> None:
    kind = KINDS[spec.kind]
    codec = kind.codec()
    if kind.transport == "serial":
        write_serial(path, b"".join(data for _, data in units))
    elif kind.transport == "udp":
        port = codec.DEFAULT_PORT
        write_pcap(path, units, src=(UDP_SOURCE_HOST, UDP_SOURCE_PORT), dst=(UDP_SOURCE_HOST, port),
                   start_ns=CAPTURE_START_NS)
    else:
        vid, pid, product = next(ids for ids in codec.USB_IDS if ids[1] == spec.hid_product_id)
        write_hid_dump(path, units, meta={"vid": vid, "pid": pid, "product": product})


def write_shipped_streams(out_dir: str | Path) -> list[Path]:
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    for spec in SHIPPED:
        kind = KINDS[spec.kind]
        units = encode_stream(spec)
        rng = random.Random(f"{SEED}:{spec.kind}")
        for corrupt, data in ((False, units), (True, corrupt_units(units, kind.transport, rng))):
            path = stream_path(out_dir, kind, corrupt)
            write_stream(path, spec, data)
            written.append(path)
    return written


if __name__ == "__main__":
    import sys

    write_shipped_streams(sys.argv[1] if len(sys.argv) > 1 else "data/streams")
