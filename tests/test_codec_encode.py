"""encode refuses what every receiver's decode would (review of issue 37, finding 15): the
publisher is lossless, so a message too large for the receivers was sent, dropped by each of
them, and the sender never knew. And the largest map the vision service builds from the real
ontology fits."""

from __future__ import annotations

import numpy as np
import pytest

from htnlift.common import codec
from htnlift.common.messages import AgentPose, CameraFrame, EpisodeEvent, MapSnapshot

from .alfred import ALFRED_ROOT, needs_alfred


def _frame(**kw) -> CameraFrame:
    base = dict(robot="r", episode_id="e", step=1, pose=AgentPose(0, 0, 0, 0, 0),
                depth=np.zeros((4, 4), np.float32), instance_ids=np.zeros((4, 4), np.int32), classes={})  # fmt: skip
    return CameraFrame(**{**base, **kw})


@pytest.mark.parametrize(
    "msg, said",
    [
        (_frame(classes={i: "A" for i in range(codec.MAX_CONTAINER_LEN + 1)}), "more than"),
        (_frame(depth=np.zeros((1, 1, 1, 1, 1), np.float32)), "dimensions"),
        (_frame(depth=np.zeros((4, 4), np.complex64)), "dtype"),
        (MapSnapshot("r", "e", 1, 0.05, 0, 0, ["c"], np.zeros((170, 320, 320), np.uint8)), "bytes"),
        (EpisodeEvent("r", "e", "stage", "x" * (codec.MAX_ENVELOPE_BYTES + 10)), "string or bytes"),
    ],
)
def test_encode_refuses_what_receivers_would_drop(msg, said):
    with pytest.raises(codec.CodecError, match=said):
        codec.encode(msg)


@needs_alfred
def test_the_largest_map_of_the_real_ontology_encodes_within_the_payload_limit():
    from htnlift.common.alfred import load_ontology
    from htnlift.vision.spec import MapSpec

    channels = len(load_ontology(ALFRED_ROOT).world_classes) + 2  # every class, obstacle, explored
    size = MapSpec().size
    snap = MapSnapshot(
        "r", "e", 1, 0.05, 0, 0, [f"c{i}" for i in range(channels)], np.zeros((channels, size, size), np.uint8)
    )
    payload = codec.encode(snap)
    assert len(payload) <= codec.MAX_PAYLOAD_BYTES
    assert codec.decode(payload, MapSnapshot).data.shape == (channels, size, size)


def test_a_zero_dimensional_array_keeps_its_shape():
    """Found by the property tests: np.ascontiguousarray made a 0-d array 1-d on the wire."""
    snap = MapSnapshot("r", "e", 1, 0.05, 0, 0, [], np.array(7, np.uint8))
    assert codec.decode(codec.encode(snap), MapSnapshot).data.shape == ()
    strided = np.arange(16, dtype=np.int32).reshape(4, 4)[:, ::2]  # not contiguous: sent in C order
    frame = _frame(depth=np.zeros((4, 4), np.float32), instance_ids=strided)
    assert (codec.decode(codec.encode(frame), CameraFrame).instance_ids == strided).all()
