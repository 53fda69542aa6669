"""host.tensorboard: event files written by hand, read back with protobuf's own decoder (tensorboardX's
generated classes) and checked record by record."""

import struct

import numpy as np
import pytest

from ddpg_jax.host import tensorboard as tb
from ddpg_jax.host.logger import Logger
from ddpg_jax.host.rundir import TENSORBOARD

event_pb2 = pytest.importorskip("tensorboardX.proto.event_pb2")


def read_records(path):
    """Every TFRecord's data, its two masked CRCs checked."""
    raw, out, i = path.read_bytes(), [], 0
    while i < len(raw):
        (n,) = struct.unpack_from("<Q", raw, i)
        assert struct.unpack_from("<I", raw, i + 8)[0] == tb.masked_crc(raw[i : i + 8])
        data = raw[i + 12 : i + 12 + n]
        assert struct.unpack_from("<I", raw, i + 12 + n)[0] == tb.masked_crc(data)
        out.append(data)
        i += 12 + n + 4
    assert i == len(raw)
    return out


def test_crc32c_known_values():
    assert tb.crc32c(b"123456789") == 0xE3069283  # the CRC-32C check value (RFC 3720, B.4)
    assert tb.crc32c(b"") == 0
    assert tb.crc32c(bytes(32)) == 0x8A9136AA  # RFC 3720 B.4: 32 bytes of zeros
    assert tb.crc32c(b"\xff" * 32) == 0x62A8AB43  # and of ones
    # masked: rotate right by 15, add 0xA282EAD8 (hand-derived from the check value)
    c = 0xE3069283
    assert tb.masked_crc(b"123456789") == (((c >> 15) | (c << 17)) + 0xA282EAD8) & 0xFFFFFFFF


def test_event_decodes_with_protobuf():
    data = tb.event(1234.5, 300_000, scalars={"loss/critic": 0.25, "charts/episodic_return": -3.5})
    e = event_pb2.Event.FromString(data)
    assert (e.wall_time, e.step) == (1234.5, 300_000)
    assert [(v.tag, v.simple_value) for v in e.summary.value] == [
        ("loss/critic", 0.25),
        ("charts/episodic_return", -3.5),
    ]
    assert event_pb2.Event.FromString(tb.event(0.0, -2)).step == -2  # int64: ten-byte varint
    big = event_pb2.Event.FromString(tb.event(0.0, 1, scalars={"a": -1e39, "b": float("nan")})).summary
    assert big.value[0].simple_value == -np.inf and np.isnan(big.value[1].simple_value)  # float32's
    assert (
        event_pb2.Event.FromString(tb.event(0.0, 0, version="brain.Event:2")).file_version == "brain.Event:2"
    )


def test_logger_writes_scalars_tensorboard_reads(tmp_path):
    log = Logger(tmp_path)
    lines = [
        {"step": 5120, "loss/critic": 0.125, "charts/episodic_return": 12.75, "note": "skipped"},
        {"step": 35072, "loss/critic": 1 / 3, "eval/episodic_return": 801.2},
    ]
    for line in lines:
        log.write(line)
    (path,) = (tmp_path / TENSORBOARD).glob("events.out.tfevents.*")
    log.close()
    events = [event_pb2.Event.FromString(d) for d in read_records(path)]
    assert events[0].file_version == "brain.Event:2"
    assert len(events) == 3
    for e, line in zip(events[1:], lines, strict=True):
        assert e.step == line["step"]
        want = {k: v for k, v in line.items() if k != "step" and isinstance(v, float)}
        got = {v.tag: v.simple_value for v in e.summary.value}
        assert list(got) == list(want)
        np.testing.assert_array_equal(np.float32(list(got.values())), np.float32(list(want.values())))
