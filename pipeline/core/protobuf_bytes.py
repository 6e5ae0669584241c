"""The two pieces of protobuf's encoding the wire formats write by hand (pipeline/core/wire.py,
pipeline/core/wire_frame.py): a varint and a schema's ``FileDescriptorSet``."""

from __future__ import annotations

from google.protobuf import descriptor_pb2


def varint(n: int) -> bytes:
    """``n`` (≥ 0) as a protobuf base-128 varint: 7 bits per byte, low first, high bit = more."""
    out = bytearray()
    while n >= 0x80:
        out.append((n & 0x7F) | 0x80)
        n >>= 7
    out.append(n)
    return bytes(out)


def file_descriptor_set(file_proto: descriptor_pb2.FileDescriptorProto) -> bytes:
    """The serialised ``FileDescriptorSet`` of one ``.proto`` file: an MCAP Schema record's data
    for the protobuf encoding, which readers decode without this package."""
    fds = descriptor_pb2.FileDescriptorSet()
    fds.file.append(file_proto)
    return fds.SerializeToString()
