"""An independent decoder of lidar-ins wire messages, written from schemas/messages.md alone.

Reads the document's postcard layout rules as stated there (LEB128 varints, zigzag i64,
little-endian IEEE floats, arrays without a length, Vec/String with one), each named message's
field table (fields in declaration order) and its documented example, and prints the decoded
examples as JSON: {"schema": N, "MsgName": {field: value, ...}, ...}. Non-finite floats print
as null. Only flat messages are read (fields of primitive types, fixed arrays of them, String,
Vec of a primitive): a field of another type is an error naming it.

tests/messages.rs checks the output against the Rust decoder's values: a field added to a type
without its row in the document (or in the wrong place) makes the two disagree.

    python decode_messages.py schemas/messages.md GnssMsg ImuMsg ...
"""

import json
import math
import re
import struct
import sys


class Reader:
    def __init__(self, data):
        self.data, self.pos = data, 0

    def take(self, n):
        if self.pos + n > len(self.data):
            raise ValueError('payload ends early')
        b = self.data[self.pos:self.pos + n]
        self.pos += n
        return b

    def varint(self):
        value, shift = 0, 0
        while True:
            b = self.take(1)[0]
            value |= (b & 0x7F) << shift
            shift += 7
            if b < 0x80:
                return value


def finite(x):
    return x if math.isfinite(x) else None


def primitive(r, ty):
    if ty == 'u8':
        return r.take(1)[0]
    if ty in ('u16', 'u32', 'u64'):
        return r.varint()
    if ty == 'i64':
        z = r.varint()
        return (z >> 1) ^ -(z & 1)
    if ty == 'f64':
        return finite(struct.unpack('<d', r.take(8))[0])
    if ty == 'f32':
        return finite(struct.unpack('<f', r.take(4))[0])
    if ty == 'String':
        return r.take(r.varint()).decode('utf-8')
    raise ValueError(f'type {ty} is not a flat one this decoder reads')


def value(r, ty):
    ty = ty.strip()
    m = re.fullmatch(r'\[(.+);\s*(\d+)\]', ty)
    if m:
        return [value(r, m.group(1)) for _ in range(int(m.group(2)))]
    m = re.fullmatch(r'Vec<(.+)>', ty)
    if m:
        return [value(r, m.group(1)) for _ in range(r.varint())]
    return primitive(r, ty)


def split_types(cell):
    """`i64, u64, String` → three types; commas inside `[f64; 3]` or `Vec<…>` do not split."""
    out, depth, cur = [], 0, ''
    for ch in cell:
        depth += ch in '[<'
        depth -= ch in ']>'
        if ch == ',' and depth == 0:
            out.append(cur.strip())
            cur = ''
        else:
            cur += ch
    return out + [cur.strip()]


def fields(doc, name):
    """The (field, type) rows of `name`'s table, in order."""
    head = re.search(r'^### `' + re.escape(name) + r'`.*$', doc, re.M)
    if not head:
        raise ValueError(f'no section for {name}')
    rows = []
    for line in doc[head.end():].splitlines()[1:]:
        if not line.startswith('|'):
            if rows or line.startswith('### '):
                break  # the first table of the section only
            continue
        cells = [c.strip() for c in line.strip().strip('|').split('|')]
        if cells[0] in ('field', '---'):
            continue
        names = re.findall(r'`(\w+)`', cells[0])
        types = split_types(cells[1])
        if len(types) == 1:
            types = types * len(names)
        if len(types) != len(names):
            raise ValueError(f'{name}: row {line!r} has {len(names)} names, {len(types)} types')
        rows.extend(zip(names, types))
    return rows


def example(doc, name):
    m = re.search(r'^`' + re.escape(name) + r'` example: `([0-9a-f]+)`', doc, re.M)
    if not m:
        raise ValueError(f'no example for {name}')
    return bytes.fromhex(m.group(1))


def main():
    doc = open(sys.argv[1], encoding='utf-8').read()
    schema = int(re.search(r'Schema version: \*\*(\d+)\*\*', doc).group(1))
    out = {'schema': schema}
    for name in sys.argv[2:]:
        r = Reader(example(doc, name))
        version = r.varint()
        if version != schema:
            raise ValueError(f'{name}: example of schema {version}, document {schema}')
        out[name] = {f: value(r, ty) for f, ty in fields(doc, name)}
        if r.pos != len(r.data):
            raise ValueError(f'{name}: {len(r.data) - r.pos} bytes after the last field')
    json.dump(out, sys.stdout)


if __name__ == '__main__':
    main()
