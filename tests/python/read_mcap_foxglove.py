#!/usr/bin/env python3
"""Read an MCAP recording with the `mcap` package (an independent reader) and report, per
channel: schema name and encoding, message encoding, message count, and how many messages fail
their JSON schema (every `required` field present, JSON types as declared, recursively).

  read_mcap_foxglove.py REC.mcap  ->  {"TOPIC": {"schema": ..., "schema_encoding": ...,
                                      "message_encoding": ..., "count": N, "invalid": K,
                                      "first_error": "..."}}
"""
import json
import sys

from mcap.reader import make_reader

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
with open(sys.argv[1], "rb") as f:
    for schema, channel, message in make_reader(f).iter_messages():
        c = out.setdefault(channel.topic, {
            "schema": schema.name, "schema_encoding": schema.encoding,
            "message_encoding": channel.message_encoding, "count": 0, "invalid": 0,
            "first_error": None,
        })
        c["count"] += 1
        err = check(json.loads(message.data), json.loads(schema.data), "$")
        if err:
            c["invalid"] += 1
            c["first_error"] = c["first_error"] or err
json.dump(out, sys.stdout)
