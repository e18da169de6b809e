"""MessagePack codec for :class:`~capsule_actors.messages.Message` types.

Every message type encodes to plain MessagePack (msgspec) and has a JSON Schema
(``msgspec.json.schema``) that the recorder stores as the MCAP channel schema,
so a recording is self-describing. The schema name is
``<module>.<TypeName>/v<schema_version>``; :func:`type_from_schema_name` maps
it back to the class when a recording is replayed.

Decoding validates: a payload that is not valid MessagePack, has a wrong field
type, a missing field or an unknown field raises
:class:`~capsule_actors.errors.DecodeError` naming the type and the path.
"""

from __future__ import annotations

import importlib
import json
import sys
from typing import Any

import msgspec

from capsule_actors.errors import DecodeError
from capsule_actors.messages import Message

MESSAGE_ENCODING = "msgpack"
SCHEMA_ENCODING = "jsonschema"
# Largest payload we will decode; a length beyond this is a corrupt record,
# not a message (a 1024-sample A-scan is ~4.2 kB; a volume slice < 4 MB).
MAX_PAYLOAD_BYTES = 64 * 1024 * 1024
# Modules a recording may name as the home of a message type. Anything else
# must already be imported (a recording must not make us import arbitrary code).
TRUSTED_MODULE_PREFIX = "capsule_actors"

# Message types with one large trailing bytes field, by "module.Type": the recorder
# stores that field packed (runtime._writer.pack_tail; read_recording restores the
# exact bytes) and live runs encode them off the loop. Kept here, not on the
# message classes, so messages.py stays what the algorithms see.
BULK_BYTES_FIELDS: dict[str, str] = {"capsule_actors.messages.Volume": "voxels"}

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
    """The MCAP schema name of a type: ``module.TypeName/v<schema_version>``."""
    _check_message_type(msg_type)
    return f"{msg_type.__module__}.{msg_type.__qualname__}/v{msg_type.schema_version}"


def json_schema(msg_type: type[Message]) -> bytes:
    """The type's JSON Schema as canonical UTF-8 JSON (sorted keys).

    ``bytes`` fields appear as base64 strings in JSON Schema terms; on the wire
    (MessagePack) they are ``bin`` values.
    """
    _check_message_type(msg_type)
    schema = msgspec.json.schema(msg_type)
    schema["$comment"] = f"{schema_name(msg_type)}; message encoding {MESSAGE_ENCODING}"
    return json.dumps(schema, sort_keys=True, separators=(",", ":")).encode()


def type_from_schema_name(name: str) -> type[Message]:
    """Resolve a schema name written by :func:`schema_name` back to its class.

    Raises
    ------
    DecodeError
        The name is malformed, its module is not trusted, the type does not
        exist, is not a Message, or its version differs from the recorded one.
    """
    path, sep, version = name.rpartition("/v")
    module_name, dot, qualname = path.rpartition(".")
    if not sep or not dot or not version.isdigit():
        raise DecodeError(f"schema name {name!r} is not of the form module.Type/vN")
    if module_name not in sys.modules and not (
        module_name == TRUSTED_MODULE_PREFIX or module_name.startswith(TRUSTED_MODULE_PREFIX + ".")
    ):
        raise DecodeError(f"schema {name!r}: module {module_name!r} is not trusted")
    try:
        module = importlib.import_module(module_name)
    except ImportError as exc:
        raise DecodeError(f"schema {name!r}: cannot import {module_name!r}") from exc
    msg_type = getattr(module, qualname, None)
    if not (isinstance(msg_type, type) and issubclass(msg_type, Message)):
        raise DecodeError(f"schema {name!r}: {qualname!r} is not a Message type")
    if msg_type.schema_version != int(version):
        raise DecodeError(
            f"schema {name!r}: recorded version {version}, code has {msg_type.schema_version}"
        )
    return msg_type


def bulk_field(msg_type: type[Message]) -> str | None:
    """The large trailing bytes field of ``msg_type`` (:data:`BULK_BYTES_FIELDS`), if any."""
    return BULK_BYTES_FIELDS.get(f"{msg_type.__module__}.{msg_type.__qualname__}")


def _check_message_type(msg_type: type[Message]) -> None:
    if not (isinstance(msg_type, type) and issubclass(msg_type, Message)):
        raise TypeError(f"expected a Message subclass, got {msg_type!r}")
