#!/usr/bin/env python3
"""Skyhook's wire contract in Python, read from schemas/messages.toml and schemas/keys.toml.

A reference client for anyone who does not write Rust: every message is decoded and encoded
generically from the schema files (no type is written by hand here), with the varint limits
and the value constraints that schemas/README.md states. Standard library only (Python 3.11+,
for tomllib); `listen` also needs `pip install eclipse-zenoh`.

    python3 schemas/python/skyhook_wire.py check              # every golden file, both ways
    python3 schemas/python/skyhook_wire.py decode PayloadObservation 03002a...
    python3 schemas/python/skyhook_wire.py listen sim0 state posterior   # live, over Zenoh
    python3 schemas/python/skyhook_wire.py listen sim0 --connect tcp/10.0.0.2:7447
    python3 schemas/python/skyhook_wire.py stream             # "<key> <hex>" lines on stdin

Decoded messages are JSON objects with the schema's field names: unsigned integers as numbers,
f64 as numbers, bool, string as text, bytes as a list of byte values, seq and arrays as
lists, enums as their variant name (the same JSON the Rust types give with serde_json).

As a library:

    from skyhook_wire import Schema
    schema = Schema.load()                    # the schemas/ this file sits in
    message = schema.decode("PayloadObservation", payload)
    payload = schema.encode("PayloadObservation", message)
    name = schema.message_of_key("skyhook/sim0/state")    # "PayloadObservation"
"""

from __future__ import annotations

import json
import math
import pathlib
import re
import struct
import sys
import tomllib
import unicodedata
from dataclasses import dataclass
from typing import Any

SCHEMAS = pathlib.Path(__file__).resolve().parent.parent

# Most bytes an unsigned varint of each width may take, and the largest value it holds.
VARINT_WIDTHS = {"u16": (3, 2**16 - 1), "u32": (5, 2**32 - 1), "u64": (10, 2**64 - 1)}
# Signed integers (none on Skyhook's wire today, but postcard's rules): i8 is one raw byte,
# two's complement; wider ones are zigzag varints of the unsigned type of their width.
SIGNED = {"i16": "u16", "i32": "u32", "i64": "u64"}
# The hidden varints: seq/string/bytes lengths are usize (u64 on the hosts Skyhook runs on),
# enum variant indices u32.
LENGTH_WIDTH = "u64"
VARIANT_WIDTH = "u32"


class WireError(ValueError):
    """Bytes that are not a message of the schema, or a value the schema refuses; `field` is
    the dotted path of the offending field."""

    def __init__(self, field: str, reason: str):
        super().__init__(f"field `{field}`: {reason}" if field else reason)
        self.field, self.reason = field, reason


@dataclass
class Field:
    name: str
    type: str
    constraints: dict[str, Any]


class Reader:
    def __init__(self, data: bytes):
        self.data, self.pos = data, 0

    def take(self, n: int, field: str) -> bytes:
        if self.pos + n > len(self.data):
            raise WireError(field, f"needs {n} bytes, {len(self.data) - self.pos} left")
        chunk = self.data[self.pos : self.pos + n]
        self.pos += n
        return chunk

    def varint(self, width: str, field: str) -> int:
        max_bytes, max_value = VARINT_WIDTHS[width]
        value = 0
        for i in range(max_bytes):
            byte = self.take(1, field)[0]
            value |= (byte & 0x7F) << (7 * i)
            if not byte & 0x80:
                if value > max_value:
                    raise WireError(field, f"varint {value} does not fit a {width}")
                return value
        raise WireError(field, f"varint longer than a {width}'s {max_bytes} bytes")


def varint_bytes(value: int) -> bytes:
    out = bytearray()
    while True:
        byte = value & 0x7F
        value >>= 7
        if value:
            out.append(byte | 0x80)
        else:
            out.append(byte)
            return bytes(out)


ARRAY = re.compile(r"^\[(.+); (\d+)\]$")
SEQ = re.compile(r"^seq<(.+)>$")


class Schema:
    """messages.toml and keys.toml, and what they say about bytes."""

    def __init__(self, messages: dict, keys: dict):
        self.version: int = messages["schema_version"]
        self.structs: dict[str, list[Field]] = {
            name: [
                Field(f["name"], f["type"], {k: v for k, v in f.items() if k not in ("name", "type", "unit", "doc")})
                for f in s["fields"]
            ]
            for name, s in messages.get("structs", {}).items()
        }
        self.enums: dict[str, list[str]] = {
            name: e["variants"] for name, e in messages.get("enums", {}).items()
        }
        self.keys: dict[str, dict] = keys["keys"]

    @classmethod
    def load(cls, messages: pathlib.Path | None = None, keys: pathlib.Path | None = None) -> "Schema":
        messages = messages or SCHEMAS / "messages.toml"
        keys = keys or SCHEMAS / "keys.toml"
        with open(messages, "rb") as m, open(keys, "rb") as k:
            return cls(tomllib.load(m), tomllib.load(k))

    def message_of_key(self, key: str) -> str:
        """The message a key `skyhook/<drone>/<suffix>` carries."""
        parts = key.split("/", 2)
        if len(parts) != 3 or parts[0] != "skyhook":
            raise WireError("", f"{key!r} is not a Skyhook data key")
        entry = self.keys.get(parts[2])
        if entry is None:
            raise WireError("", f"no key {parts[2]!r} in keys.toml")
        return entry["message"]

    # Decoding -------------------------------------------------------------------------------

    def decode(self, name: str, data: bytes) -> dict:
        """One message's bytes, whole: trailing bytes, a wrong schema version or a value the
        constraints refuse is a WireError naming the field."""
        r = Reader(bytes(data))
        value = self._read(r, name, "")
        if r.pos != len(r.data):
            raise WireError("", f"{len(r.data) - r.pos} trailing bytes after a {name}")
        version = value.get("header", {}).get("schema_version")
        if version is not None and version != self.version:
            raise WireError("header.schema_version", f"{version}, this schema is {self.version}")
        self.validate(name, value)
        return value

    def _read(self, r: Reader, type_: str, path: str) -> Any:
        if type_ == "u8":
            return r.take(1, path)[0]
        if type_ in VARINT_WIDTHS:
            return r.varint(type_, path)
        if type_ == "i8":
            return struct.unpack("<b", r.take(1, path))[0]
        if type_ in SIGNED:
            z = r.varint(SIGNED[type_], path)
            return (z >> 1) ^ -(z & 1)
        if type_ == "f64":
            return struct.unpack("<d", r.take(8, path))[0]
        if type_ == "bool":
            byte = r.take(1, path)[0]
            if byte > 1:
                raise WireError(path, f"a bool is 0 or 1, got {byte}")
            return byte == 1
        if type_ == "string":
            raw = r.take(r.varint(LENGTH_WIDTH, path), path)
            try:
                return raw.decode("utf-8")
            except UnicodeDecodeError as e:
                raise WireError(path, f"not UTF-8: {e}") from None
        if type_ == "bytes":
            return list(r.take(r.varint(LENGTH_WIDTH, path), path))
        if m := SEQ.match(type_):
            n = r.varint(LENGTH_WIDTH, path)
            if n > len(r.data) - r.pos:
                raise WireError(path, f"a sequence of {n} in {len(r.data) - r.pos} bytes")
            return [self._read(r, m[1], f"{path}[{i}]") for i in range(n)]
        if m := ARRAY.match(type_):
            return [self._read(r, m[1], f"{path}[{i}]") for i in range(int(m[2]))]
        if type_ in self.enums:
            index = r.varint(VARIANT_WIDTH, path)
            variants = self.enums[type_]
            if index >= len(variants):
                raise WireError(path, f"variant {index} of {type_}, which has {len(variants)}")
            return variants[index]
        if type_ in self.structs:
            return {
                f.name: self._read(r, f.type, f"{path}.{f.name}" if path else f.name)
                for f in self.structs[type_]
            }
        raise WireError(path, f"unknown type {type_!r} in the schema")

    # Encoding -------------------------------------------------------------------------------

    def encode(self, name: str, value: dict, check: bool = True) -> bytes:
        """A message as bytes, shortest varints (what Skyhook writes); the value is checked
        against the constraints first (`check=False` writes what a receiver should refuse,
        for tests)."""
        if check:
            self.validate(name, value)
        out = bytearray()
        self._write(out, name, value, "")
        return bytes(out)

    def _write(self, out: bytearray, type_: str, v: Any, path: str) -> None:
        if type_ == "u8":
            if not (isinstance(v, int) and 0 <= v <= 255):
                raise WireError(path, f"{v!r} is not a u8")
            out.append(v)
        elif type_ in VARINT_WIDTHS:
            limit = VARINT_WIDTHS[type_][1]
            if not (isinstance(v, int) and not isinstance(v, bool) and 0 <= v <= limit):
                raise WireError(path, f"{v!r} is not a {type_}")
            out += varint_bytes(v)
        elif type_ == "i8":
            out += struct.pack("<b", v)
        elif type_ in SIGNED:
            bits = 8 * {"i16": 2, "i32": 4, "i64": 8}[type_]
            if not (isinstance(v, int) and -(2 ** (bits - 1)) <= v < 2 ** (bits - 1)):
                raise WireError(path, f"{v!r} is not an {type_}")
            out += varint_bytes((v << 1) ^ (v >> (bits - 1)) if v < 0 else v << 1)
        elif type_ == "f64":
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                raise WireError(path, f"{v!r} is not a number")
            out += struct.pack("<d", float(v))
        elif type_ == "bool":
            if not isinstance(v, bool):
                raise WireError(path, f"{v!r} is not a bool")
            out.append(1 if v else 0)
        elif type_ == "string":
            raw = v.encode("utf-8")
            out += varint_bytes(len(raw)) + raw
        elif type_ == "bytes":
            out += varint_bytes(len(v)) + bytes(v)
        elif m := SEQ.match(type_):
            out += varint_bytes(len(v))
            for i, item in enumerate(v):
                self._write(out, m[1], item, f"{path}[{i}]")
        elif m := ARRAY.match(type_):
            if len(v) != int(m[2]):
                raise WireError(path, f"{len(v)} elements for a {type_}")
            for i, item in enumerate(v):
                self._write(out, m[1], item, f"{path}[{i}]")
        elif type_ in self.enums:
            if v not in self.enums[type_]:
                raise WireError(path, f"{v!r} is not a {type_} ({self.enums[type_]})")
            out += varint_bytes(self.enums[type_].index(v))
        elif type_ in self.structs:
            fields = self.structs[type_]
            missing = [f.name for f in fields if f.name not in v]
            extra = sorted(set(v) - {f.name for f in fields})
            if missing or extra:
                raise WireError(path, f"a {type_} needs {missing} and has no {extra}")
            for f in fields:
                self._write(out, f.type, v[f.name], f"{path}.{f.name}" if path else f.name)
        else:
            raise WireError(path, f"unknown type {type_!r} in the schema")

    # Constraints ----------------------------------------------------------------------------

    def validate(self, type_: str, value: Any, path: str = "") -> None:
        """What a receiver refuses (schemas/README.md, "Value ranges"): every f64 finite, and
        each field's own constraints from messages.toml."""
        if type_ == "f64":
            if not math.isfinite(value):
                raise WireError(path, f"must be finite, got {value}")
        elif m := SEQ.match(type_) or ARRAY.match(type_):
            for i, item in enumerate(value):
                self.validate(m[1], item, f"{path}[{i}]")
        elif type_ in self.structs:
            for f in self.structs[type_]:
                at = f"{path}.{f.name}" if path else f.name
                self.validate(f.type, value[f.name], at)
                self._constrain(f, value, at)

    def _constrain(self, f: Field, parent: dict, path: str) -> None:
        v, c = parent[f.name], f.constraints
        if "min" in c and v < c["min"]:
            raise WireError(path, f"{v} is below {c['min']}")
        if "max" in c and v > c["max"]:
            raise WireError(path, f"{v} is above {c['max']}")
        if "above" in c and not v > c["above"]:
            raise WireError(path, f"must be above {c['above']}, got {v}")
        if "each_above" in c:
            for i, x in enumerate(v):
                if not x > c["each_above"]:
                    raise WireError(f"{path}[{i}]", f"must be above {c['each_above']}, got {x}")
        if "len" in c:
            n = len(v.encode("utf-8")) if isinstance(v, str) else len(v)
            lo, hi = c["len"]
            if not lo <= n <= hi:
                raise WireError(path, f"length {n} outside {lo}..={hi}")
        if "len_as" in c and len(v) != len(parent[c["len_as"]]):
            raise WireError(path, f"{len(v)} entries, {c['len_as']} has {len(parent[c['len_as']])}")
        if "len_at_most" in c and len(v) > len(parent[c["len_at_most"]]):
            raise WireError(path, f"{len(v)} entries, more than {c['len_at_most']}'s {len(parent[c['len_at_most']])}")
        if c.get("text") == "no_control" and any(unicodedata.category(ch) == "Cc" for ch in v):
            raise WireError(path, "control characters are not allowed")
        if "unit_norm" in c:
            norm = math.sqrt(sum(x * x for x in v))
            if abs(norm - 1.0) > c["unit_norm"]:
                raise WireError(path, f"must be a unit quaternion, its norm is {norm}")
        if "len_is" in c:
            want = 1
            for factor in c["len_is"]:
                want *= parent[factor]
            if len(v) != want:
                raise WireError(path, f"{len(v)} bytes, {' × '.join(c['len_is'])} is {want}")
        if "at_least_pixels_of" in c:
            width_field, encoding_field = c["at_least_pixels_of"]
            per_pixel = {"Bgr8": 3, "Mono8": 1}[parent[encoding_field]]
            if v < parent[width_field] * per_pixel:
                raise WireError(path, f"{v} is less than {width_field} × {per_pixel} bytes per pixel")


def main(argv: list[str]) -> int:
    messages = None
    if argv[:1] == ["--messages"] and len(argv) >= 2:
        messages, argv = pathlib.Path(argv[1]), argv[2:]
    schema = Schema.load(messages)
    if argv[:1] == ["check"]:
        return 1 if check_goldens(schema, verbose=True) else 0
    if len(argv) == 2 and argv[0] == "mutants":
        # Every *.toml in the folder, a copy of messages.toml with one change: one JSON line
        # each saying whether the goldens noticed.
        for path in sorted(pathlib.Path(argv[1]).glob("*.toml")):
            try:
                failures = check_goldens(Schema.load(path), verbose=False)
            except WireError as e:
                failures = [str(e)]
            print(json.dumps({"mutant": path.stem, "caught": bool(failures), "how": failures[:1]}))
        return 0
    if argv[:1] == ["violations"]:
        for case in violations(schema):
            print(json.dumps(case))
        return 0
    if len(argv) == 3 and argv[0] == "decode":
        print(json.dumps(schema.decode(argv[1], bytes.fromhex(argv[2]))))
        return 0
    if argv[:1] == ["stream"]:
        # One "<key> <hex> [expected JSON]" line in, one JSON line out: {"key", "message",
        # "value", "reencodes"} (and "as_expected" when an expected value was given) or
        # {"key", "error"}.
        for line in sys.stdin:
            key, _, rest = line.strip().partition(" ")
            payload, _, expected = rest.partition(" ")
            if not key:
                continue
            try:
                name = schema.message_of_key(key)
                data = bytes.fromhex(payload)
                value = schema.decode(name, data)
                out = {"key": key, "message": name, "value": value, "reencodes": schema.encode(name, value) == data}
                if expected:
                    out["as_expected"] = value == json.loads(expected)
            except (WireError, ValueError) as e:
                out = {"key": key, "error": str(e)}
            print(json.dumps(out), flush=True)
        return 0
    if len(argv) >= 2 and argv[0] == "listen":
        return listen(schema, argv[1], argv[2:])
    print(__doc__, file=sys.stderr)
    return 2


def check_goldens(schema: Schema, verbose: bool) -> list[str]:
    """Every golden file decodes to its expected values (golden/<Message>.json) and encodes back
    to the same bytes. Returns what failed."""
    golden = SCHEMAS / "golden"
    failures = []
    for hex_file in sorted(golden.glob("*.hex")):
        name, _, variant = hex_file.stem.partition(".")
        data = bytes.fromhex(hex_file.read_text().strip())
        try:
            value = schema.decode(name, data)
            expected = json.loads((golden / f"{name}.json").read_text())[variant or "canonical"]
            if value != expected:
                raise WireError("", "decodes to other values than its .json")
            if schema.encode(name, value) != data:
                raise WireError("", "does not encode back to the same bytes")
            if verbose:
                print(f"ok {hex_file.name}")
        except (ValueError, KeyError, TypeError, OSError, OverflowError, struct.error) as e:
            failures.append(f"{hex_file.name}: {e}")
            if verbose:
                print(f"FAILED {hex_file.name}: {e}")
    return failures


# Violations: for the test that ties these constraints to the Rust decoder -----------------------


def _fields_referenced(fields: list[Field]) -> set[str]:
    """Fields another field's constraint refers to: changing them alone breaks that one."""
    out = set()
    for f in fields:
        for key in ("len_as", "len_at_most"):
            if key in f.constraints:
                out.add(f.constraints[key])
        for key in ("len_is", "at_least_pixels_of"):
            out.update(f.constraints.get(key, []))
    return out


def violations(schema: Schema):
    """Cases built from each golden's values: one field changed to break one constraint
    ("refused", naming the field), or to sit on a bound or at its type's extremes ("accepted").
    Each case: {"message", "case", "expect", "field", "hex"}."""
    golden = SCHEMAS / "golden"
    for json_file in sorted(golden.glob("*.json")):
        name = json_file.stem
        for variant, value in json.loads(json_file.read_text()).items():
            for case, expect, field, changed in _cases(schema, name, value, ""):
                yield {
                    "message": name,
                    "case": f"{variant}: {case}",
                    "expect": expect,
                    "field": field,
                    "hex": schema.encode(name, changed, check=False).hex(),
                }


def _set(value: dict, field: str, new) -> dict:
    out = dict(value)
    out[field] = new
    return out


def _cases(schema: Schema, type_: str, value: dict, prefix: str):
    """(case, expect, field path, changed value) for struct `type_`'s `value`."""
    fields = schema.structs[type_]
    referenced = _fields_referenced(fields)
    for f in fields:
        path = f"{prefix}{f.name}"
        v, c = value[f.name], f.constraints
        if path == "header.schema_version":
            continue
        t = f.type
        seq, arr = SEQ.match(t), ARRAY.match(t)
        if t in schema.structs:
            for case, expect, field, inner in _cases(schema, t, v, f"{path}."):
                yield case, expect, field, _set(value, f.name, inner)
            continue
        if (seq or arr) and (seq or arr)[1] in schema.structs and v:
            element = (seq or arr)[1]
            for case, expect, field, inner in _cases(schema, element, v[0], f"{path}[0]."):
                yield case, expect, field, _set(value, f.name, [inner] + v[1:])
        if t == "f64":
            yield f"{path} = NaN", "refused", path, _set(value, f.name, math.nan)
            yield f"{path} = inf", "refused", path, _set(value, f.name, math.inf)
        if (seq or arr) and (seq or arr)[1] == "f64" and v:
            yield f"{path}[0] = NaN", "refused", f"{path}[0]", _set(value, f.name, [math.nan] + v[1:])
        free = f.name not in referenced
        if t in VARINT_WIDTHS or t == "u8":
            top = 255 if t == "u8" else VARINT_WIDTHS[t][1]
            lo, hi = c.get("min", 0), c.get("max", top)
            if "above" in c:
                lo = c["above"] + 1
            if lo > 0:
                yield f"{path} = {lo - 1}", "refused", path, _set(value, f.name, lo - 1)
            if hi < top:
                yield f"{path} = {hi + 1}", "refused", path, _set(value, f.name, hi + 1)
            if free:
                for edge in (lo, hi):
                    yield f"{path} = {edge}", "accepted", path, _set(value, f.name, edge)
        if t == "f64":
            lo = c.get("min", -sys.float_info.max)
            hi = c.get("max", sys.float_info.max)
            if "min" in c:
                yield f"{path} below its min", "refused", path, _set(value, f.name, math.nextafter(lo, -math.inf))
            if "max" in c:
                yield f"{path} above its max", "refused", path, _set(value, f.name, math.nextafter(hi, math.inf))
            if "above" in c:
                yield f"{path} = {c['above']}", "refused", path, _set(value, f.name, float(c["above"]))
                lo = math.nextafter(float(c["above"]), math.inf)
            if free:
                for edge in (lo, hi):
                    yield f"{path} = {edge!r}", "accepted", path, _set(value, f.name, edge)
        if "each_above" in c and v:
            yield f"{path}[0] = {c['each_above']}", "refused", f"{path}[0]", _set(value, f.name, [float(c["each_above"])] + v[1:])
        if t in schema.enums and free:
            for variant in schema.enums[t]:
                yield f"{path} = {variant}", "accepted", path, _set(value, f.name, variant)
        if t == "bool":
            for b in (False, True):
                yield f"{path} = {b}", "accepted", path, _set(value, f.name, b)
        if "len" in c:
            lo, hi = c["len"]
            for n, expect in ((lo - 1, "refused"), (hi + 1, "refused"), (lo, "accepted"), (hi, "accepted")):
                if n < 0 or (expect == "accepted" and not free and not _resizable(fields, f.name)):
                    continue
                changed = _resized(schema, fields, value, f, n)
                if changed is not None:
                    yield f"{path} of length {n}", expect, path, changed
        for key in ("len_as", "len_is"):
            if key in c and (seq or t == "bytes"):
                element = v[0] if v else (0 if t == "bytes" else None)
                if element is not None:
                    yield f"{path} one longer", "refused", path, _set(value, f.name, v + [element])
        if "len_at_most" in c and v:
            n = len(value[c["len_at_most"]]) + 1
            yield f"{path} longer than {c['len_at_most']}", "refused", path, _set(value, f.name, (v * n)[:n])
        if "at_least_pixels_of" in c:
            width, encoding = c["at_least_pixels_of"]
            per_pixel = {"Bgr8": 3, "Mono8": 1}[value[encoding]]
            yield f"{path} a byte short of a row", "refused", path, _set(value, f.name, value[width] * per_pixel - 1)
        if c.get("text") == "no_control":
            for bad in ("\x07", "\x85"):
                yield f"{path} with {bad!r}", "refused", path, _set(value, f.name, "planner" + bad)
        if "unit_norm" in c:
            eps = c["unit_norm"]
            yield f"{path} scaled by 1 + 2 eps", "refused", path, _set(value, f.name, [x * (1 + 2 * eps) for x in v])
            yield f"{path} scaled by 1 + eps / 2", "accepted", path, _set(value, f.name, [x * (1 + eps / 2) for x in v])


def _resizable(fields: list[Field], name: str) -> bool:
    """A length that other fields follow (len_as, len_at_most) can still be changed with them."""
    return not any(name in f.constraints.get(k, []) for f in fields for k in ("len_is", "at_least_pixels_of"))


def _resized(schema: Schema, fields: list[Field], value: dict, f: Field, n: int):
    """`value` with field `f` made `n` long (a string of n bytes; a seq repeating its first
    element), and the fields that follow its length made to fit; None if there is nothing to
    repeat."""
    v = value[f.name]
    if f.type == "string":
        changed = _set(value, f.name, "x" * n)
    else:
        if not v:
            return None
        changed = _set(value, f.name, (v * (n // len(v) + 1))[:n])
    for other in fields:
        if other.constraints.get("len_as") == f.name:
            w = value[other.name]
            changed[other.name] = (w * (n // max(len(w), 1) + 1))[:n] if w else w
        if other.constraints.get("len_at_most") == f.name:
            changed[other.name] = value[other.name][:n]
    return changed


def listen(schema: Schema, drone: str, args: list[str]) -> int:
    """Subscribes to `skyhook/<drone>/<suffix>` for each suffix (everything if none) on the
    hub (`--connect ENDPOINT`, tcp/127.0.0.1:7447 by default) and prints each message as a
    JSON line {"key", "message", "value"}; what does not decode is named on stderr. Holds the
    liveliness token skyhook/<drone>/alive/python-client while it listens; stops at the end
    of stdin (Enter at a terminal)."""
    import zenoh  # pip install eclipse-zenoh (deploy/quickstart installs it)

    endpoint = "tcp/127.0.0.1:7447"
    if args[:1] == ["--connect"] and len(args) >= 2:
        endpoint, args = args[1], args[2:]
    config = zenoh.Config()
    config.insert_json5("mode", '"client"')
    config.insert_json5("connect/endpoints", json.dumps([endpoint]))
    config.insert_json5("scouting/multicast/enabled", "false")
    import threading

    # Zenoh calls back on several threads: one line at a time.
    printing = threading.Lock()
    with zenoh.open(config) as session:

        def show(sample) -> None:
            key = str(sample.key_expr)
            try:
                name = schema.message_of_key(key)
                line = json.dumps({"key": key, "message": name, "value": schema.decode(name, bytes(sample.payload.to_bytes()))})
                with printing:
                    print(line, flush=True)
            except WireError as e:
                with printing:
                    print(f"dropped a bad message on {key}: {e}", file=sys.stderr, flush=True)

        subscribers = [
            session.declare_subscriber(f"skyhook/{drone}/{suffix}", show) for suffix in args or ["**"]
        ]
        token = session.liveliness().declare_token(f"skyhook/{drone}/alive/python-client")
        print("listening; press Enter to stop", file=sys.stderr, flush=True)
        sys.stdin.readline()
        token.undeclare()
        for subscriber in subscribers:
            subscriber.undeclare()
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main(sys.argv[1:]))
    except BrokenPipeError:
        sys.exit(0)
