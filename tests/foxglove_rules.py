"""What Foxglove's readers accept, written from the rules of its open-source message parsers (Foxglove
Studio's and Lichtblick's mcap-support): a channel they cannot parse is dropped from every panel.

JSON Schema (`jsonschema`): the root and every nested object have "type": "object" and "properties"; each
property's "type" is one string of boolean, string (no contentEncoding but base64), number, integer, object
or array (or a "oneOf" of numeric "const"s); an array's "items" is boolean, string, number, integer or
object: so no "$ref", no type lists such as ["number", "null"], no arrays of arrays.

Protobuf (`protobuf`): the schema data is a FileDescriptorSet that resolves alone (every import inside
it), and the schema name is a message type in it; then every message must decode with that type.
"""

from __future__ import annotations

from typing import Any

from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

SCALAR_TYPES = {"boolean", "string", "number", "integer"}


def json_schema_problems(schema: Any, path: str = "$") -> list[str]:
    """Every reason Foxglove's JSON-Schema reader would reject `schema` (empty: accepted)."""
    if not isinstance(schema, dict) or schema.get("type") != "object":
        return [f'{path}: expected "type": "object", got {schema.get("type") if isinstance(schema, dict) else schema!r}']
    props = schema.get("properties")
    if not isinstance(props, dict):
        return [f"{path}: an object needs a 'properties' map"]
    problems: list[str] = []
    for name, field in props.items():
        where = f"{path}.{name}"
        if not isinstance(field, dict):
            problems.append(f"{where}: not a schema")
            continue
        if "$ref" in field:
            problems.append(f"{where}: $ref is not resolved")
            continue
        if isinstance(field.get("oneOf"), list):
            if not all(isinstance(a, dict) and isinstance(a.get("const"), (int, float)) for a in field["oneOf"]):
                problems.append(f"{where}: oneOf alternatives must be numeric consts")
            continue
        kind = field.get("type")
        if not isinstance(kind, str):
            problems.append(f"{where}: type {kind!r} is not read (type lists and missing types are not)")
        elif kind in SCALAR_TYPES:
            if kind == "string" and field.get("contentEncoding") not in (None, "base64"):
                problems.append(f"{where}: contentEncoding {field['contentEncoding']!r}")
        elif kind == "object":
            problems += json_schema_problems(field, where)
        elif kind == "array":
            items = field.get("items")
            item_kind = items.get("type") if isinstance(items, dict) else None
            if not isinstance(item_kind, str):
                problems.append(f"{where}: array items of type {item_kind!r} are not read")
            elif item_kind == "object":
                problems += json_schema_problems(items, f"{where}[]")
            elif item_kind not in SCALAR_TYPES:
                problems.append(f"{where}: array items of type {item_kind!r} (arrays of arrays and type lists "
                                "are not read)")
            elif item_kind == "string" and "contentEncoding" in items:
                problems.append(f"{where}: contentEncoding on array items")
        else:
            problems.append(f"{where}: type {kind!r} is not read (type lists, null and missing types are not)")
    return problems


def protobuf_message_class(schema_name: str, data: bytes) -> Any:
    """The message class of `schema_name` built from the FileDescriptorSet `data` alone, as Foxglove
    builds it; raises (KeyError, TypeError, ...) if the set does not resolve or lacks the type."""
    fds = descriptor_pb2.FileDescriptorSet.FromString(data)
    pool = descriptor_pool.DescriptorPool()  # empty: nothing but what the file carries
    for f in fds.file:
        pool.Add(f)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(schema_name))
