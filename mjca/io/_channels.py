"""A file's schemas and channels, registered once each on an ``mcap.writer.Writer``-like
writer (``register_schema``, ``register_channel``): what a ``SessionWriter`` (``mjca.io.writer``)
writes its messages on.

A topic has one channel: asking for it again with the same schema name, encoding, data and
message encoding gives the same id; with others, a ``ValueError``. A schema used by several
topics is registered once.
"""

from __future__ import annotations

import json
from typing import Any, Mapping

__all__ = ["ChannelRegistry", "json_schema_data", "proto_schema_data"]


def proto_schema_data(cls) -> bytes:
    """The schema data of a protobuf class's channel: its FileDescriptorSet."""
    from mcap_protobuf.schema import build_file_descriptor_set

    return build_file_descriptor_set(cls).SerializeToString()


def json_schema_data(schema: Mapping[str, Any]) -> bytes:
    """The schema data of a JSON channel: the JSON schema's text."""
    return json.dumps(schema, sort_keys=True).encode()


class ChannelRegistry:
    """The channels of one file, registered on ``writer`` as first asked for.

    ``channels``: topic -> (channel id, (schema name, schema encoding, schema data, message
    encoding)).
    """

    def __init__(self, writer):
        self._writer = writer
        self._schemas: dict[tuple, int] = {}
        self.channels: dict[str, tuple[int, tuple]] = {}
        self._json_channels: dict[str, tuple[str, Mapping[str, Any], int]] = {}  # topic -> (name, schema, id)

    def channel(self, topic: str, schema_name: str, schema_encoding: str, schema_data: bytes,
                message_encoding: str, channel_metadata: Mapping[str, str] | None = None) -> int:
        """The id of ``topic``'s channel (registered, with its schema, on first use)."""
        key = (schema_name, schema_encoding, schema_data, message_encoding)
        known = self.channels.get(topic)
        if known is not None:
            if known[1] != key:
                raise ValueError(
                    f"topic {topic!r} is already written as {known[1][0]!r} ({known[1][3]}), "
                    f"cannot also write {schema_name!r} ({message_encoding})"
                )
            return known[0]
        schema_key = (schema_name, schema_encoding, schema_data)
        schema_id = self._schemas.get(schema_key)
        if schema_id is None:
            schema_id = self._writer.register_schema(name=schema_name, encoding=schema_encoding, data=schema_data)
            self._schemas[schema_key] = schema_id
        channel = self._writer.register_channel(
            topic=topic,
            message_encoding=message_encoding,
            schema_id=schema_id,
            metadata={str(k): str(v) for k, v in (channel_metadata or {}).items()},
        )
        self.channels[topic] = (channel, key)
        return channel

    def proto_channel(self, topic: str, cls) -> int:
        """The id of ``topic``'s channel of protobuf class ``cls``."""
        known = self.channels.get(topic)
        if known is not None and known[1][0] == cls.DESCRIPTOR.full_name:
            return known[0]
        return self.channel(topic, cls.DESCRIPTOR.full_name, "protobuf", proto_schema_data(cls), "protobuf")

    def json_channel(self, topic: str, name: str, schema: Mapping[str, Any]) -> int:
        """The id of ``topic``'s JSON channel of schema ``name`` (a JSON schema)."""
        # Hot path (a command every control step): serialise a schema once per topic and schema
        # object, not once per message; another name or schema object is checked as before.
        known = self._json_channels.get(topic)
        if known is not None and known[0] == name and known[1] is schema:
            return known[2]
        channel = self.channel(topic, name, "jsonschema", json_schema_data(schema), "json")
        self._json_channels[topic] = (name, schema, channel)
        return channel
