#!/usr/bin/env python3
"""Decode Skyhook's PayloadObservation (key skyhook/<drone>/state) without Rust.

A reference for non-Rust clients: the postcard layout of schemas/messages.toml, by hand.

    python3 schemas/decode_state.py --golden        # decode schemas/golden/PayloadObservation.hex
    python3 schemas/decode_state.py --listen sim0   # live, with `pip install eclipse-zenoh`
"""
import json
import os
import pathlib
import struct
import sys

SCHEMA_VERSION = 3


class Reader:
    def __init__(self, data: bytes):
        self.data, self.pos = data, 0

    def varint(self) -> int:
        value, shift = 0, 0
        while True:
            if self.pos >= len(self.data):
                raise ValueError("truncated varint")
            byte = self.data[self.pos]
            self.pos += 1
            value |= (byte & 0x7F) << shift
            if not byte & 0x80:
                return value
            shift += 7
            if shift > 63:
                raise ValueError("varint too long")

    def f64(self) -> float:
        if self.pos + 8 > len(self.data):
            raise ValueError("truncated f64")
        (value,) = struct.unpack_from("<d", self.data, self.pos)
        self.pos += 8
        return value

    def boolean(self) -> bool:
        byte = self.data[self.pos]
        self.pos += 1
        if byte > 1:
            raise ValueError("invalid bool")
        return byte == 1

    def stamp(self) -> dict:
        return {"wall_time_ns": self.varint(), "sim_time_ns": self.varint()}

    def header(self) -> dict:
        header = {"schema_version": self.varint(), "seq": self.varint(), "stamp": self.stamp()}
        if header["schema_version"] != SCHEMA_VERSION:
            raise ValueError(f"schema version {header['schema_version']}, expected {SCHEMA_VERSION}")
        return header


def decode_payload_observation(data: bytes) -> dict:
    r = Reader(data)
    message = {
        "header": r.header(),
        "tick": r.varint(),
        "frame_seq": r.varint(),
        "frame_stamp": r.stamp(),
        "valid": r.boolean(),
        "state": {"u_frac": r.f64(), "v_frac": r.f64(), "area_frac": r.f64()},
        "u_px": r.f64(),
        "v_px": r.f64(),
        "area_px2": r.f64(),
        "image_width": r.varint(),
        "image_height": r.varint(),
    }
    if r.pos != len(data):
        raise ValueError(f"{len(data) - r.pos} trailing bytes")
    return message


def main() -> None:
    if len(sys.argv) == 2 and sys.argv[1] == "--golden":
        golden = pathlib.Path(__file__).with_name("golden") / "PayloadObservation.hex"
        print(json.dumps(decode_payload_observation(bytes.fromhex(golden.read_text().strip()))))
    elif len(sys.argv) == 3 and sys.argv[1] == "--listen":
        import zenoh  # pip install eclipse-zenoh

        config = zenoh.Config()
        config.insert_json5("mode", '"client"')
        config.insert_json5("connect/endpoints", '["tcp/127.0.0.1:7447"]')
        with zenoh.open(config) as session:
            def show(sample):
                try:
                    print(json.dumps(decode_payload_observation(bytes(sample.payload.to_bytes()))))
                except ValueError as e:
                    print(f"dropped a bad message on {sample.key_expr}: {e}", file=sys.stderr)
                except BrokenPipeError:
                    os._exit(0)

            session.declare_subscriber(f"skyhook/{sys.argv[2]}/state", show)
            input("listening; press Enter to stop\n")
    else:
        print(__doc__, file=sys.stderr)
        sys.exit(2)


if __name__ == "__main__":
    main()
