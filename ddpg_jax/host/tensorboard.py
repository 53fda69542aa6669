"""TensorBoard scalars without a TensorBoard library: an event file written by hand.

An event file (`events.out.tfevents.<time>.<host>`) is a sequence of TFRecords, each

    uint64 length | uint32 masked_crc32c(length) | data[length] | uint32 masked_crc32c(data)

(little endian; masked(c) = ((c >> 15) | (c << 17)) + 0xA282EAD8 mod 2³², CRC-32C: the Castagnoli
polynomial), whose data is a serialised `tensorboard.Event` protobuf. The first record carries
`file_version = "brain.Event:2"`; each later one `wall_time`, `step` and a `Summary` of
`(tag, simple_value)` pairs — the only messages a scalar needs, so they are encoded here field by
field (protobuf wire format: varint keys `field << 3 | wire_type`).

Why not tensorboardX: importing its writer imports torch, boto3, google.cloud.storage and comet_ml
when they are installed (for tensors and remote log directories this package never uses) — 3.4 s of
a 10 s warm start on the GPU image, where torch is installed (benchmarks/RESULTS.md, issue #19).
"""

from __future__ import annotations

import math
import socket
import struct
import time
from pathlib import Path

_POLY = 0x82F63B78  # CRC-32C (Castagnoli), reflected
_TABLE = []
for _n in range(256):
    _c = _n
    for _ in range(8):
        _c = (_c >> 1) ^ _POLY if _c & 1 else _c >> 1
    _TABLE.append(_c)


def crc32c(data: bytes) -> int:
    """CRC-32C of `data` (crc32c(b"123456789") == 0xE3069283)."""
    crc = 0xFFFFFFFF
    for b in data:
        crc = _TABLE[(crc ^ b) & 0xFF] ^ (crc >> 8)
    return crc ^ 0xFFFFFFFF


def masked_crc(data: bytes) -> int:
    """TFRecord's masked CRC: the CRC rotated right by 15 bits plus a constant."""
    c = crc32c(data)
    return (((c >> 15) | (c << 17)) + 0xA282EAD8) & 0xFFFFFFFF


def record(data: bytes) -> bytes:
    """One TFRecord around `data`."""
    n = struct.pack("<Q", len(data))
    return n + struct.pack("<I", masked_crc(n)) + data + struct.pack("<I", masked_crc(data))


def _varint(v: int) -> bytes:
    v &= (1 << 64) - 1  # int64 two's complement, as protobuf encodes a negative int64
    out = bytearray()
    while v > 0x7F:
        out.append(v & 0x7F | 0x80)
        v >>= 7
    out.append(v)
    return bytes(out)


def _float32(v: float) -> bytes:
    try:
        return struct.pack("<f", v)
    except OverflowError:  # beyond float32's range: ±inf, as a float32 cast gives
        return struct.pack("<f", math.copysign(math.inf, v))


def _bytes_field(field: int, payload: bytes) -> bytes:  # wire type 2: length-delimited
    return _varint(field << 3 | 2) + _varint(len(payload)) + payload


def event(
    wall_time: float, step: int, *, scalars: dict[str, float] | None = None, version: str = ""
) -> bytes:
    """A serialised `Event{wall_time: 1 (double), step: 2 (int64), file_version: 3, summary: 5}`,
    its summary `Summary{value: 1 (repeated Value{tag: 1, simple_value: 2 (float)})}`."""
    out = _varint(1 << 3 | 1) + struct.pack("<d", wall_time) + _varint(2 << 3 | 0) + _varint(step)
    if version:
        out += _bytes_field(3, version.encode())
    if scalars:
        values = b"".join(
            _bytes_field(1, _bytes_field(1, tag.encode()) + _varint(2 << 3 | 5) + _float32(v))
            for tag, v in scalars.items()
        )
        out += _bytes_field(5, values)
    return out


class EventWriter:
    """Scalars into a new event file under `logdir`; every `add_scalars` is on disk when it returns."""

    def __init__(self, logdir: str | Path):
        logdir = Path(logdir)
        logdir.mkdir(parents=True, exist_ok=True)
        now = time.time()
        self.path = logdir / f"events.out.tfevents.{int(now)}.{socket.gethostname()}"
        self.file = open(self.path, "ab")  # noqa: SIM115 - closed in close()
        self.file.write(record(event(now, 0, version="brain.Event:2")))
        self.file.flush()

    def add_scalars(self, step: int, scalars: dict[str, float]) -> None:
        """One event at `step`, stamped now, holding every `tag: value` of `scalars`."""
        if scalars:
            self.file.write(record(event(time.time(), step, scalars=scalars)))
            self.file.flush()

    def close(self) -> None:
        self.file.close()
