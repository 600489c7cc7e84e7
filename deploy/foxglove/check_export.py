#!/usr/bin/env python3
"""Reads a Foxglove export (`skyhook export --foxglove`) with the `mcap` Python package and
decodes its view channels with Foxglove's published schemas: the protobuf ones with the
`foxglove-schemas-protobuf` classes (and, independently, with the descriptors the file carries),
the JSON ones against the required fields of the JSON schema each channel carries.

    python3 -m venv /tmp/mcap-venv
    /tmp/mcap-venv/bin/pip install mcap mcap-protobuf-support foxglove-schemas-protobuf
    /tmp/mcap-venv/bin/python deploy/foxglove/check_export.py FLIGHT.foxglove.mcap

Prints one line per channel (messages, what was checked) and exits non-zero on the first
message that does not decode.
"""

import json
import sys
from collections import Counter

from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.ImageAnnotations_pb2 import ImageAnnotations
from foxglove_schemas_protobuf.Log_pb2 import Log
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

PUBLISHED = {
    "foxglove.CompressedImage": CompressedImage,
    "foxglove.ImageAnnotations": ImageAnnotations,
    "foxglove.Log": Log,
    "foxglove.SceneUpdate": SceneUpdate,
}


def main(path: str) -> int:
    counts: Counter = Counter()
    checked: dict = {}
    embedded = DecoderFactory()
    decoders: dict = {}
    with open(path, "rb") as f:
        reader = make_reader(f)
        for schema, channel, message in reader.iter_messages():
            topic = channel.topic
            counts[topic] += 1
            if channel.message_encoding == "protobuf":
                published = PUBLISHED.get(schema.name)
                if published is None:
                    print(f"{topic}: schema {schema.name} is not one of Foxglove's published ones")
                    return 1
                decoded = published.FromString(message.data)
                if channel.id not in decoders:
                    decoders[channel.id] = embedded.decoder_for("protobuf", schema)
                again = decoders[channel.id](message.data)
                if again.SerializeToString() != decoded.SerializeToString():
                    print(f"{topic}: the file's own descriptor decodes it differently")
                    return 1
                if schema.name == "foxglove.CompressedImage" and decoded.format != "jpeg":
                    print(f"{topic}: format {decoded.format!r}")
                    return 1
                checked[topic] = f"{schema.name} (published class and the file's descriptor)"
            elif channel.message_encoding == "json":
                value = json.loads(message.data)
                required = json.loads(schema.data).get("required", [])
                missing = [k for k in required if k not in value]
                if missing:
                    print(f"{topic}: message lacks {missing}")
                    return 1
                checked[topic] = f"JSON, {len(required)} required fields present"
            else:
                print(f"{topic}: message encoding {channel.message_encoding!r}")
                return 1
    for topic in sorted(counts):
        print(f"{topic:22} {counts[topic]:6} messages  {checked.get(topic, '')}")
    return 0


if __name__ == "__main__":
    if len(sys.argv) != 2:
        print(__doc__)
        sys.exit(2)
    sys.exit(main(sys.argv[1]))
