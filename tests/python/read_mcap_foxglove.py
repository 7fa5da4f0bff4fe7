#!/usr/bin/env python3
"""Read an MCAP recording with the `mcap` package (an independent reader) and report, per
channel: schema name and encoding, message encoding, message count, and how many messages fail
their JSON schema (every `required` field present, JSON types as declared, recursively).

CDR channels (`ros2msg` schemas) are decoded with `rosbags` from the recording's own schema
text alone (an empty type store); the report adds each type's RIHS01 hash from that text and
from rosbags' stock Jazzy store (equal when the definitions are ROS 2's), and every message's
stamp, frames and pose.

  read_mcap_foxglove.py REC.mcap  ->  {"TOPIC": {"schema": ..., "schema_encoding": ...,
                                      "message_encoding": ..., "count": N, "invalid": K,
                                      "first_error": "...",
                                      CDR only: "rihs01": ..., "rihs01_stock": ...,
                                      "poses": [[sec, nanosec, frame_id, child_frame_id,
                                                 x, y, z, qx, qy, qz, qw], ...]}}
"""
import json
import sys

from mcap.reader import make_reader
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

SEPARATOR = "=" * 80


def store_from_schema(name, text):
    """A type store holding only the types the schema text defines."""
    store = get_typestore(Stores.EMPTY)
    sections = text.split(SEPARATOR + "\n")
    types = get_types_from_msg(sections[0], name)
    for section in sections[1:]:
        head, _, body = section.partition("\n")
        assert head.startswith("MSG: "), head
        pkg, typ = head[5:].split("/")
        types.update(get_types_from_msg(body, f"{pkg}/msg/{typ}"))
    store.register(types)
    return store


def pose_row(msg):
    """Stamp, frames and pose of an Odometry or PoseWithCovarianceStamped."""
    p = msg.pose.pose
    child = getattr(msg, "child_frame_id", None)
    return [msg.header.stamp.sec, msg.header.stamp.nanosec, msg.header.frame_id, child,
            p.position.x, p.position.y, p.position.z,
            p.orientation.x, p.orientation.y, p.orientation.z, p.orientation.w]


def cdr_message(c, schema, data, stores):
    if schema.name not in stores:
        stores[schema.name] = store_from_schema(schema.name, schema.data.decode())
        c["rihs01"] = stores[schema.name].hash_rihs01(schema.name)
        c["rihs01_stock"] = get_typestore(Stores.ROS2_JAZZY).hash_rihs01(schema.name)
        c["poses"] = []
    try:
        c["poses"].append(pose_row(stores[schema.name].deserialize_cdr(data, schema.name)))
    except Exception as e:  # noqa: BLE001 - any decoding failure is reported, not raised
        c["invalid"] += 1
        c["first_error"] = c["first_error"] or repr(e)

TYPES = {"object": dict, "array": list, "string": str, "boolean": bool}


def check(value, schema, path):
    """The first violation of `schema` by `value`, or None."""
    t = schema.get("type")
    if t == "number":
        ok = isinstance(value, (int, float)) and not isinstance(value, bool)
    elif t == "integer":
        ok = isinstance(value, int) and not isinstance(value, bool)
    elif t in TYPES:
        ok = isinstance(value, TYPES[t])
    else:
        ok = True
    if not ok:
        return f"{path}: expected {t}, got {type(value).__name__}"
    if t in ("number", "integer"):
        if "minimum" in schema and value < schema["minimum"]:
            return f"{path}: {value} < minimum {schema['minimum']}"
        if "maximum" in schema and value > schema["maximum"]:
            return f"{path}: {value} > maximum {schema['maximum']}"
    if t == "object":
        for key in schema.get("required", []):
            if key not in value:
                return f"{path}: required field '{key}' missing"
        for key, sub in schema.get("properties", {}).items():
            if key in value:
                err = check(value[key], sub, f"{path}.{key}")
                if err:
                    return err
    if t == "array" and "items" in schema:
        for i, item in enumerate(value):
            err = check(item, schema["items"], f"{path}[{i}]")
            if err:
                return err
    return None


out = {}
stores = {}
with open(sys.argv[1], "rb") as f:
    for schema, channel, message in make_reader(f).iter_messages():
        c = out.setdefault(channel.topic, {
            "schema": schema.name, "schema_encoding": schema.encoding,
            "message_encoding": channel.message_encoding, "count": 0, "invalid": 0,
            "first_error": None,
        })
        c["count"] += 1
        if channel.message_encoding == "cdr":
            cdr_message(c, schema, message.data, stores)
            continue
        err = check(json.loads(message.data), json.loads(schema.data), "$")
        if err:
            c["invalid"] += 1
            c["first_error"] = c["first_error"] or err
json.dump(out, sys.stdout)
