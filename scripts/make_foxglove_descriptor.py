#!/usr/bin/env python3
"""Writes the protobuf schema of foxglove.CompressedImage that recordings embed.

MCAP's `protobuf` schema encoding stores a serialized google.protobuf.FileDescriptorSet
holding the message's file and every file it imports. This takes them from Foxglove's own
precompiled schemas (PyPI `foxglove-schemas-protobuf`), so the bytes are Foxglove's, not a
transcription:

    .venv/bin/python scripts/make_foxglove_descriptor.py \
        runtime/src/recording/foxglove_compressed_image.fds
"""
import sys

from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from google.protobuf import descriptor_pb2


def descriptor_set(message) -> bytes:
    fds = descriptor_pb2.FileDescriptorSet()
    seen = set()

    def add(fd):
        if fd.name in seen:
            return
        seen.add(fd.name)
        for dep in fd.dependencies:
            add(dep)
        proto = descriptor_pb2.FileDescriptorProto()
        fd.CopyToProto(proto)
        fds.file.append(proto)

    add(message.DESCRIPTOR.file)
    return fds.SerializeToString(deterministic=True)


if __name__ == "__main__":
    if len(sys.argv) != 2:
        sys.exit("usage: make_foxglove_descriptor.py OUT.fds")
    data = descriptor_set(CompressedImage)
    with open(sys.argv[1], "wb") as f:
        f.write(data)
    print(f"wrote {sys.argv[1]}: {len(data)} bytes")
