"""MessagePack codec for :class:`~capsule_actors.messages.Message` types.

Every message type encodes to plain MessagePack (msgspec) and has a JSON Schema
(``msgspec.json.schema``) that the recorder stores as the MCAP channel schema,
so a recording is self-describing. The schema name is
``<schema_id>/v<schema_version>``: ``schema_id`` is a stable name each message
class declares (independent of where the class lives), and
:func:`type_from_schema_name` maps it back to the class through a table of the
project's message types; a name in a file is never imported.

Decoding validates: a payload that is not valid MessagePack, has a wrong field
type, a missing field or an unknown field raises
:class:`~capsule_actors.errors.DecodeError` naming the type and the path.
"""

from __future__ import annotations

import importlib
import json
from typing import Any

import msgspec

from capsule_actors.errors import DecodeError
from capsule_actors.messages import Message

MESSAGE_ENCODING = "msgpack"
SCHEMA_ENCODING = "jsonschema"
# Largest payload we will decode; a length beyond this is a corrupt record,
# not a message (a 1024-sample A-scan is ~4.2 kB; a volume slice < 4 MB).
MAX_PAYLOAD_BYTES = 64 * 1024 * 1024
# The project's modules that define message types: imported (a fixed list, never
# a name from a file) before a schema name is looked up, so every type of the
# product, the runtime and its demos is in the table.
MESSAGE_MODULES: tuple[str, ...] = (
    "capsule_actors.messages",
    "capsule_actors.procedure.machine",
    "capsule_actors.runtime.records",
    "capsule_actors.runtime.demo",
    "capsule_actors.runtime.bench",
    "capsule_actors.actors.planner",
)

# Message types with one large trailing bytes field, by "module.Type": the recorder
# stores that field packed (runtime._writer.pack_tail; read_recording restores the
# exact bytes) and live runs encode them off the loop. Kept here, not on the
# message classes, so messages.py stays what the algorithms see.
BULK_BYTES_FIELDS: dict[str, str] = {"capsule_actors.messages.Volume": "voxels"}  # by schema_id

_ENCODER = msgspec.msgpack.Encoder()
_DECODERS: dict[type[Message], msgspec.msgpack.Decoder[Any]] = {}


def encode(msg: Message) -> bytes:
    """Encode a message as MessagePack bytes (deterministic: fields in declaration order)."""
    return _ENCODER.encode(msg)


def decode(msg_type: type[Message], data: bytes) -> Message:
    """Decode and validate ``data`` as ``msg_type``.

    Raises
    ------
    DecodeError
        The payload is not valid MessagePack for ``msg_type``; the message names
        the type and the failing path (for example ``$.seq``).
    """
    decoder = _DECODERS.get(msg_type)
    if decoder is None:
        _check_message_type(msg_type)
        decoder = msgspec.msgpack.Decoder(msg_type)
        _DECODERS[msg_type] = decoder
    if len(data) > MAX_PAYLOAD_BYTES:
        raise DecodeError(f"{msg_type.__name__}: payload of {len(data)} bytes exceeds limit")
    try:
        return decoder.decode(data)
    except msgspec.ValidationError as exc:
        raise DecodeError(f"{msg_type.__name__}: invalid payload: {exc}") from exc
    except msgspec.DecodeError as exc:
        raise DecodeError(f"{msg_type.__name__}: malformed MessagePack: {exc}") from exc


def schema_name(msg_type: type[Message]) -> str:
    """The MCAP schema name of a type: ``schema_id/v<schema_version>``."""
    return f"{_schema_id(msg_type)}/v{msg_type.schema_version}"


def json_schema(msg_type: type[Message]) -> bytes:
    """The type's JSON Schema as canonical UTF-8 JSON (sorted keys).

    ``bytes`` fields appear as base64 strings in JSON Schema terms; on the wire
    (MessagePack) they are ``bin`` values.
    """
    _check_message_type(msg_type)
    schema = msgspec.json.schema(msg_type)
    schema["$comment"] = f"{schema_name(msg_type)}; message encoding {MESSAGE_ENCODING}"
    return json.dumps(schema, sort_keys=True, separators=(",", ":")).encode()


def message_types() -> dict[str, type[Message]]:
    """Every message type of the project by ``schema_id`` (imports :data:`MESSAGE_MODULES`).

    Raises
    ------
    TypeError
        Two classes declare the same ``schema_id`` (a programming error).
    """
    for module_name in MESSAGE_MODULES:
        importlib.import_module(module_name)
    table: dict[str, type[Message]] = {}
    pending: list[type[Message]] = list(Message.__subclasses__())
    while pending:
        cls = pending.pop()
        pending.extend(cls.__subclasses__())
        if not cls.schema_id:
            continue
        other = table.setdefault(cls.schema_id, cls)
        if other is not cls:
            raise TypeError(f"schema_id {cls.schema_id!r} declared by {other!r} and {cls!r}")
    return table


def type_from_schema_name(name: str) -> type[Message]:
    """Resolve a schema name written by :func:`schema_name` back to its class.

    Raises
    ------
    DecodeError
        The name is malformed, names no message type of the project, or its
        version differs from the recorded one.
    """
    schema_id, sep, version = name.rpartition("/v")
    if not sep or not schema_id or not version.isdigit():
        raise DecodeError(f"schema name {name!r} is not of the form name/vN")
    msg_type = message_types().get(schema_id)
    if msg_type is None:
        raise DecodeError(f"schema {name!r}: not a message type of this project")
    if msg_type.schema_version != int(version):
        raise DecodeError(
            f"schema {name!r}: recorded version {version}, code has {msg_type.schema_version}"
        )
    return msg_type


def bulk_field(msg_type: type[Message]) -> str | None:
    """The large trailing bytes field of ``msg_type`` (:data:`BULK_BYTES_FIELDS`), if any."""
    return BULK_BYTES_FIELDS.get(_schema_id(msg_type))


def _schema_id(msg_type: type[Message]) -> str:
    _check_message_type(msg_type)
    if not msg_type.schema_id:
        raise TypeError(f"{msg_type.__qualname__} declares no schema_id")
    return msg_type.schema_id


def _check_message_type(msg_type: type[Message]) -> None:
    if not (isinstance(msg_type, type) and issubclass(msg_type, Message)):
        raise TypeError(f"expected a Message subclass, got {msg_type!r}")
