"""Schema 2: arrays travel zstd-compressed, and a receiver bounds a compressed array by the
shape and dtype it declares before it decompresses a byte; schema 1 payloads still decode."""

from __future__ import annotations

import struct

import msgpack
import numpy as np
import pytest
import zstandard

from htnlift.common import codec
from htnlift.common.camera import DEPTH_WIRE_UNIT_M, depth_to_wire, ids_to_wire
from htnlift.common.messages import AgentPose, CameraFrame, MapSnapshot
from htnlift.vision.frames import FrameRejected, check_frame, clean_depth

POSE = AgentPose(1.0, 0.9, -2.0, 90.0, 30.0)


def _room(rng) -> tuple[np.ndarray, np.ndarray]:
    """A frame like a camera's in a room: planes of depth, a few objects' masks."""
    rows = np.linspace(1.0, 4.0, 300, dtype=np.float32)[:, None]
    depth = np.broadcast_to(rows, (300, 300)).copy()
    ids = np.zeros((300, 300), dtype=np.int32)
    for k in range(1, 6):
        r, c = rng.integers(0, 250, 2)
        ids[r : r + 40, c : c + 40] = k * 37
        depth[r : r + 40, c : c + 40] = 0.8 + 0.1 * k
    return depth, ids


def _frame(depth, ids, unit=1.0) -> CameraFrame:
    return CameraFrame("r1", "e1", 3, POSE, depth, ids, {37: "Apple"}, 0.0, unit)


def _with_array(code: int, parts: list) -> bytes:
    """A MapSnapshot payload whose map is the extension `code` holding `parts`."""
    body = codec._to_wire(MapSnapshot("r1", "e1", 1, 0.05, 0.0, 0.0, ["a"], np.zeros((1, 2, 2), np.uint8)))
    body["data"] = msgpack.ExtType(code, msgpack.packb(parts, use_bin_type=True))
    return msgpack.packb({"schema": 2, "type": "MapSnapshot", "body": body}, use_bin_type=True)


def test_a_frame_at_the_wires_precision_is_a_fraction_of_schema_1s_and_decodes_exactly(measured):
    depth, ids = _room(np.random.default_rng(0))
    old = codec.encode(_frame(depth, ids), schema=1)
    new = codec.encode(_frame(depth_to_wire(depth), ids_to_wire(ids), DEPTH_WIRE_UNIT_M))
    assert msgpack.unpackb(new, ext_hook=lambda c, d: c, strict_map_key=False)["schema"] == 2
    back = codec.decode(new, CameraFrame)
    assert back.depth.dtype == np.uint16 and back.instance_ids.dtype == np.uint16
    np.testing.assert_array_equal(back.instance_ids, ids)
    # what vision maps: the depth within half a millimetre of the camera's
    assert np.abs(clean_depth(back.depth, back.depth_unit_m) - depth).max() <= DEPTH_WIRE_UNIT_M / 2 + 1e-6
    check_frame(back, "htnlift/r1/camera/frame", 300, 300)
    assert len(old) > 8 * len(new)
    assert codec.decode(old, CameraFrame).depth.dtype == np.float32  # the previous release's frames still read
    measured("a 300 x 300 frame of planes and masks", f"schema 1 {len(old)} bytes, schema 2 {len(new)}")


def test_noise_that_does_not_compress_is_sent_raw():
    noise = np.random.default_rng(1).integers(0, 256, (64, 64), dtype=np.uint8)
    payload = codec.encode(MapSnapshot("r", "e", 1, 0.05, 0.0, 0.0, ["a"], noise[None]))
    np.testing.assert_array_equal(codec.decode(payload, MapSnapshot).data[0], noise)
    assert len(payload) > noise.nbytes  # stored, not "compressed" larger


def test_depth_beyond_the_wires_range_or_missing_is_no_return_or_saturates():
    d = np.array([[np.nan, -1.0, 0.0, 0.0004, 2.0004, 2.0006, 70.0, np.inf]], dtype=np.float32)
    assert depth_to_wire(d).tolist() == [[0, 0, 0, 0, 2000, 2001, 65535, 0]]
    assert ids_to_wire(np.array([[70000]])).dtype == np.int32  # ids that do not fit keep their width


@pytest.mark.parametrize(
    "case, parts, reason",
    [
        (
            "declares fewer bytes than its shape",
            ["|u1", [1, 2, 2], zstandard.ZstdCompressor().compress(b"\0" * 3)],
            "declares 3 bytes",
        ),
        (
            "does not declare its size",
            ["|u1", [1, 2, 2], zstandard.ZstdCompressor(write_content_size=False).compress(b"\0" * 4)],
            "declares -1 bytes",
        ),
        ("is not zstd", ["|u1", [1, 2, 2], b"\0\1\2\3\4\5\6\7"], "not a zstd frame"),
        (
            "has a second frame after the first",
            ["|u1", [1, 2, 2], zstandard.ZstdCompressor().compress(b"\0" * 4) * 2],
            "exactly one whole zstd frame",
        ),
        (
            "declares an array larger than any message carries",
            ["<f8", [4096, 4096], zstandard.ZstdCompressor().compress(b"\0" * 16)],
            "more than",
        ),
    ],
)
def test_a_hostile_compressed_array_is_refused_before_it_is_decompressed(case, parts, reason, measured):
    with pytest.raises(codec.CodecError, match=reason) as err:
        codec.decode(_with_array(2, parts), MapSnapshot)
    measured(f"a compressed array that {case}", f"CodecError: {err.value}")


def test_a_frame_lying_about_its_content_is_stopped_at_the_declared_size(measured):
    packed = bytearray(zstandard.ZstdCompressor(level=1).compress(b"\1" * 100_000))
    packed[5:9] = struct.pack("<I", 4)  # the header now says 4 bytes; the blocks hold 100,000
    with pytest.raises(codec.CodecError, match="corrupt") as err:
        codec.decode(_with_array(2, ["|u1", [1, 2, 2], bytes(packed)]), MapSnapshot)
    measured("a zstd frame whose header says 4 bytes and whose blocks hold 100,000", f"CodecError: {err.value}")


def test_a_uint16_depth_needs_a_cameras_unit_and_a_float_depth_metres():
    depth, ids = _room(np.random.default_rng(2))
    for unit in (0.0, 0.5, float("nan")):
        with pytest.raises(FrameRejected, match="bad_depth_unit"):
            check_frame(_frame(depth_to_wire(depth), ids, unit), "htnlift/r1/camera/frame", 300, 300)
    with pytest.raises(FrameRejected, match="bad_depth_unit"):
        check_frame(_frame(depth, ids, DEPTH_WIRE_UNIT_M), "htnlift/r1/camera/frame", 300, 300)


def test_a_noisy_frame_with_a_split_instance_is_taken(measured):
    """The noisy perception names a split instance's second half 2^20 + its id: vision once
    refused every such frame (bad_id), so through the stack a noisy episode lost frames."""
    from htnlift.sim.perception import SPLIT_ID_OFFSET

    depth, ids = _room(np.random.default_rng(3))
    ids[:10, :10] = SPLIT_ID_OFFSET + 37
    wire = ids_to_wire(ids)
    frame = codec.decode(codec.encode(_frame(depth_to_wire(depth), wire, DEPTH_WIRE_UNIT_M)), CameraFrame)
    check_frame(frame, "htnlift/r1/camera/frame", 300, 300)
    np.testing.assert_array_equal(frame.instance_ids, ids)
    measured("a noisy frame holding a split instance's id (2^20 + 37)", f"taken, ids sent as {wire.dtype}")


def _ext_code(payload: bytes, field: str = "depth") -> int:
    wire = msgpack.unpackb(payload, ext_hook=lambda c, d: c, strict_map_key=False)
    return wire["body"][field]


def test_a_noisy_depth_goes_shuffled_in_its_sensors_unit_and_decodes_within_half_of_it(measured):
    """An estimated depth (the noisy perception: 2 cm + 4% of the range) goes in centimetres, its
    bytes shuffled (high bytes, then low); a depth camera's smooth planes in millimetres, unshuffled."""
    from htnlift.sim.perception import NoisyPerception

    sensor = NoisyPerception(seed=4)
    assert sensor.depth_unit_m == 0.01 and NoisyPerception(depth_sigma_m=0.0).depth_unit_m == DEPTH_WIRE_UNIT_M
    depth, ids = _room(np.random.default_rng(4))
    noisy, _, _ = sensor.sense(1, depth, ids, {37 * k: "Apple" for k in range(1, 6)})
    unit = sensor.depth_unit_m
    mm = codec.encode(_frame(depth_to_wire(noisy), ids_to_wire(ids), DEPTH_WIRE_UNIT_M))
    cm = codec.encode(_frame(depth_to_wire(noisy, unit), ids_to_wire(ids), unit))
    assert _ext_code(cm) == codec._SHUFFLED_ZSTD_NDARRAY_EXT and len(cm) < 0.85 * len(mm)
    back = codec.decode(cm, CameraFrame)
    check_frame(back, "htnlift/r1/camera/frame", 300, 300)
    sent = noisy > 0
    assert np.abs(clean_depth(back.depth, back.depth_unit_m) - noisy)[sent].max() <= unit / 2 + 1e-6
    plain = codec.encode(_frame(depth_to_wire(depth), ids_to_wire(ids), DEPTH_WIRE_UNIT_M))
    assert _ext_code(plain) == codec._ZSTD_NDARRAY_EXT  # a smooth depth codes smaller unshuffled
    measured("a noisy 300 x 300 depth", f"{len(mm)} bytes in mm, {len(cm)} in cm shuffled")


@pytest.mark.parametrize("dtype", ["<u2", "<i4", "<f4", "<f8"])
def test_every_wide_array_round_trips_shuffled(dtype):
    a = (np.random.default_rng(5).normal(0, 50, (40, 30))).astype(dtype)
    body = codec._unzstd(codec._compressor().compress(codec._shuffle(a.tobytes(), a.itemsize)), a.nbytes)
    assert codec._unshuffle(body, a.itemsize) == a.tobytes()
    packed = zstandard.ZstdCompressor().compress(codec._shuffle(a.tobytes(), a.itemsize))
    np.testing.assert_array_equal(codec.decode(_with_array(3, [dtype, [1, 40, 30], packed]), MapSnapshot).data[0], a)


def test_a_hostile_shuffled_array_is_refused():
    with pytest.raises(codec.CodecError, match="one-byte elements"):
        codec.decode(_with_array(3, ["|u1", [1, 2, 2], zstandard.ZstdCompressor().compress(b"\0" * 4)]), MapSnapshot)
    with pytest.raises(codec.CodecError, match="declares 6 bytes"):
        codec.decode(_with_array(3, ["<u2", [1, 2, 2], zstandard.ZstdCompressor().compress(b"\0" * 6)]), MapSnapshot)


def test_a_depth_unit_no_camera_has_is_refused_before_it_is_sent():
    for unit in (0.0, 0.02, float("nan")):
        with pytest.raises(ValueError, match="depth unit"):
            depth_to_wire(np.ones((2, 2)), unit)
