#!/usr/bin/env python3
"""Independent check of a diver session.mcap with the reference Python MCAP stack.

Decodes every Foxglove channel twice (with mcap-protobuf-support from the file's own
FileDescriptorSets, and with the foxglove-schemas-protobuf classes), parses every JSON plot
channel, and decodes one exact channel (default: scene) by the layout in recorder/README.md
with struct + numpy, checking the tensor table against the payload.

Prints one JSON line: {"channels": {topic: count}, "exact": {...}, "foxglove": {...}} and
exits non-zero on the first failure.

pip install mcap mcap-protobuf-support foxglove-schemas-protobuf numpy
"""
import json
import struct
import sys

import numpy as np
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage

# The exact-channel layout (recorder/README.md, bus/src/contract.rs).
HEADER_STRUCT = "<IIQqqQQQQII"
HEADER_FIELDS = ("contract_version schema_id sequence sim_time_ns wall_time_ns frame_id "
                 "weights_version reply_to payload_len n_tensors reserved").split()
ENTRY_STRUCT = "<32sII4IQQ"
TABLE_OFFSET, ENTRY_BYTES, MAX_TENSORS = 72, 72, 24
HEADER_BYTES = TABLE_OFFSET + ENTRY_BYTES * MAX_TENSORS
DTYPES = {0: "<f4", 1: "<f8", 2: "<i4", 3: "<i8", 4: "|u1"}
FOXGLOVE = {"foxglove.SceneUpdate": SceneUpdate, "foxglove.FrameTransform": FrameTransform,
            "foxglove.RawImage": RawImage}


def decode_frame(data: bytes):
    """An exact-channel message -> (header dict, {name: numpy array})."""
    if len(data) < HEADER_BYTES:
        raise ValueError(f"message of {len(data)} bytes is shorter than the {HEADER_BYTES}-byte header")
    header = dict(zip(HEADER_FIELDS, struct.unpack_from(HEADER_STRUCT, data, 0)))
    payload = memoryview(data)[HEADER_BYTES:]
    if header["payload_len"] > len(payload):
        raise ValueError("payload_len exceeds the message")
    tensors = {}
    for i in range(header["n_tensors"]):
        name, dtype, rank, s0, s1, s2, s3, offset, length = struct.unpack_from(
            ENTRY_STRUCT, data, TABLE_OFFSET + i * ENTRY_BYTES)
        shape = (s0, s1, s2, s3)[:rank]
        dt = np.dtype(DTYPES[dtype])
        if int(np.prod(shape, dtype=np.int64)) * dt.itemsize != length:
            raise ValueError(f"tensor {name!r}: length {length} does not match shape {shape}")
        if offset + length > header["payload_len"]:
            raise ValueError(f"tensor {name!r} lies outside the payload")
        arr = np.frombuffer(payload[offset:offset + length], dtype=dt).reshape(shape)
        tensors[name.rstrip(b"\0").decode()] = arr
    return header, tensors


def main() -> int:
    path = sys.argv[1]
    exact_topic = sys.argv[2] if len(sys.argv) > 2 else "scene"
    counts, fox, exact = {}, {}, {"topic": exact_topic, "frames": 0}
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None, "no summary/statistics"
        for schema, channel, message in reader.iter_messages(log_time_order=True):
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
            if channel.message_encoding == "protobuf":
                cls = FOXGLOVE.get(schema.name)
                assert cls is not None, f"unexpected protobuf schema {schema.name}"
                decoder = DecoderFactory().decoder_for(channel.message_encoding, schema)
                dynamic = decoder(message.data)
                typed = cls.FromString(message.data)
                assert dynamic.SerializeToString() == typed.SerializeToString(), channel.topic
                if schema.name == "foxglove.SceneUpdate":
                    for e in typed.entities:
                        assert e.frame_id, f"{channel.topic}: entity {e.id} without frame"
                        assert e.timestamp.seconds > 0, f"{channel.topic}: entity {e.id} without timestamp"
                elif schema.name == "foxglove.RawImage":
                    assert typed.encoding == "rgb8" and len(typed.data) == typed.height * typed.step
                elif schema.name == "foxglove.FrameTransform":
                    q = typed.rotation
                    assert abs(q.x * q.x + q.y * q.y + q.z * q.z + q.w * q.w - 1) < 1e-6
                fox[schema.name] = fox.get(schema.name, 0) + 1
            elif channel.message_encoding == "json":
                doc = json.loads(message.data)
                assert isinstance(doc, dict), channel.topic
                fox["json"] = fox.get("json", 0) + 1
            elif channel.message_encoding == "diver.frame" and channel.topic == exact_topic:
                layout = json.loads(schema.data)
                assert layout["header_bytes"] == HEADER_BYTES and layout["header_struct"] == HEADER_STRUCT
                header, tensors = decode_frame(message.data)
                assert header["contract_version"] == layout["contract_version"]
                assert header["schema_id"] == layout["topic"]["schema_id"]
                if exact_topic == "scene":
                    assert tensors["ego"].shape == (8,), tensors["ego"].shape
                    assert tensors["gt"].ndim == 2 and tensors["gt"].shape[1] == 2
                    assert np.isfinite(tensors["gt"]).all()
                exact["frames"] += 1
                exact["last_header"] = header
                exact["tensors"] = {k: list(v.shape) for k, v in tensors.items()}
        stats_counts = {summary.channels[c].topic: n
                        for c, n in summary.statistics.channel_message_counts.items()}
        assert stats_counts == counts, f"statistics {stats_counts} != read {counts}"
        attachments = [a.name for a in reader.iter_attachments()]
        metadata = [m.name for m in reader.iter_metadata()]
    assert exact["frames"] > 0, f"no frames on exact channel {exact_topic}"
    print(json.dumps({"channels": counts, "foxglove": fox, "exact": exact,
                      "attachments": attachments, "metadata": metadata}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
