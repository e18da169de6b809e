"""Codec: round trip, schemas, and rejection of malformed payloads."""

from __future__ import annotations

import json

import msgspec
import numpy as np
import pytest

from capsule_actors.errors import DecodeError
from capsule_actors.messages import AScanBlock, Distance, JointState, f32_array, f32_bytes
from capsule_actors.runtime.codec import (
    decode,
    encode,
    json_schema,
    schema_name,
    type_from_schema_name,
)
from capsule_actors.runtime.records import Consumed, Tick


def test_round_trip_preserves_every_field_exactly() -> None:
    samples = np.linspace(0.0, 1.0, 1024, dtype=np.float32)
    msg = AScanBlock(stamp_ns=123_456_789, seq=42, sample_spacing_m=3.1e-6,
                     lines_averaged=4, samples=f32_bytes(samples))
    back = decode(AScanBlock, encode(msg))
    assert back == msg
    np.testing.assert_array_equal(f32_array(back.samples), samples)


def test_encoding_is_plain_msgpack_and_deterministic() -> None:
    msg = Distance(stamp_ns=5, seq=1, distance_m=1.5e-3, found=True, window_m=2e-4)
    data = encode(msg)
    assert data == encode(Distance(stamp_ns=5, seq=1, distance_m=1.5e-3, found=True,
                                   window_m=2e-4))
    generic = msgspec.msgpack.decode(data)
    assert generic == {"stamp_ns": 5, "seq": 1, "distance_m": 1.5e-3, "found": True,
                       "window_m": 2e-4, "capsule_distance_m": None, "lens_led": False}


def test_schema_name_and_json_schema_describe_the_type() -> None:
    assert schema_name(Tick) == "capsule_actors.runtime.records.Tick/v1"
    schema = json.loads(json_schema(JointState))
    definition = schema["$defs"]["JointState"]
    assert set(definition["required"]) == {"stamp_ns", "theta1_rad", "theta2_rad", "d3_m",
                                           "theta4_rad"}
    assert definition["properties"]["d3_m"]["type"] == "number"
    assert type_from_schema_name(schema_name(JointState)) is JointState


@pytest.mark.parametrize(("payload", "fragment"), [
    ({"stamp_ns": 1, "seq": "x", "topic": "t", "topic_seq": 0}, "$.seq"),
    ({"stamp_ns": 1, "seq": 0, "topic": "t"}, "topic_seq"),
    ({"stamp_ns": 1, "seq": 0, "topic": "t", "topic_seq": 0, "extra": 1}, "extra"),
    ([1, 2, 3], "Consumed"),
])
def test_decode_rejects_invalid_payload_naming_type_and_path(payload: object,
                                                             fragment: str) -> None:
    data = msgspec.msgpack.encode(payload)
    with pytest.raises(DecodeError) as info:
        decode(Consumed, data)
    assert "Consumed" in str(info.value)
    assert fragment in str(info.value)


@pytest.mark.parametrize("data", [b"", b"\xc1", b"\x85\xa8stamp_ns", b"\xff" * 10])
def test_decode_rejects_malformed_msgpack(data: bytes) -> None:
    with pytest.raises(DecodeError, match="Tick"):
        decode(Tick, data)


@pytest.mark.parametrize("name", ["nonsense", "os.path/v1", "capsule_actors.messages.Nope/v1",
                                  "capsule_actors.messages.Distance/v9",
                                  "capsule_actors.messages.f32_bytes/v1"])
def test_unknown_or_untrusted_schema_names_are_rejected(name: str) -> None:
    with pytest.raises(DecodeError):
        type_from_schema_name(name)


def test_every_message_type_has_its_own_stable_schema_id() -> None:
    from capsule_actors.runtime.codec import message_types

    table = message_types()
    assert len(table) >= 25
    for schema_id, cls in table.items():
        assert cls.schema_id == schema_id
        assert type_from_schema_name(schema_name(cls)) is cls
    # Frozen names: recordings made before the modules moved still resolve.
    assert table["capsule_actors.procedure.ProcedureStatus"].__name__ == "ProcedureStatus"
    assert table["capsule_actors.messages.Volume"].__name__ == "Volume"


def test_a_schema_name_is_looked_up_not_imported() -> None:
    import sys

    assert "capsule_actors.lab_nope" not in sys.modules
    with pytest.raises(DecodeError, match="not a message type"):
        type_from_schema_name("capsule_actors.lab_nope.Thing/v1")
    assert "capsule_actors.lab_nope" not in sys.modules
