#!/usr/bin/env python3
"""A Foxglove WebSocket client, independent of diver: connects to `diver viz`, negotiates the
server's advertised subprotocol, subscribes to the channels named on the command line and
decodes one message of each with `foxglove-schemas-protobuf` (SceneUpdate) or JSON (plots).
Prints one JSON object: what was advertised and what each decoded message held.

    python3 tests/foxglove/live_client.py ws://127.0.0.1:8765 /viz/w0/scene /viz/w0/plan
"""

import argparse
import json
import struct
import sys
import time

from websockets.sync.client import connect

from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform

DECODERS = {
    "foxglove.SceneUpdate": SceneUpdate,
    "foxglove.RawImage": RawImage,
    "foxglove.FrameTransform": FrameTransform,
}
# Binary server opcode of a message on a subscription (Foxglove WebSocket protocol).
MESSAGE_DATA = 0x01


def describe(schema_name, payload):
    if schema_name in DECODERS:
        msg = DECODERS[schema_name]()
        msg.ParseFromString(payload)
        if schema_name == "foxglove.SceneUpdate":
            return {
                "entities": len(msg.entities),
                "frame_ids": sorted({e.frame_id for e in msg.entities}),
                "cubes": sum(len(e.cubes) for e in msg.entities),
                "lines": sum(len(e.lines) for e in msg.entities),
                "points": sum(len(l.points) for e in msg.entities for l in e.lines),
            }
        if schema_name == "foxglove.RawImage":
            return {"width": msg.width, "height": msg.height, "encoding": msg.encoding,
                    "bytes": len(msg.data)}
        return {"transforms": 1, "parent": msg.parent_frame_id, "child": msg.child_frame_id}
    return {"json": json.loads(payload)}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("url")
    ap.add_argument("topics", nargs="+")
    ap.add_argument("--timeout", type=float, default=60.0)
    args = ap.parse_args()
    deadline = time.monotonic() + args.timeout
    out = {"advertised": [], "decoded": {}}
    with connect(args.url, subprotocols=["foxglove.sdk.v1"], open_timeout=args.timeout,
                 max_size=None) as ws:
        out["subprotocol"] = ws.subprotocol
        channels = {}      # topic -> channel
        subscribed = {}    # subscription id -> channel
        while time.monotonic() < deadline and len(out["decoded"]) < len(args.topics):
            try:
                raw = ws.recv(timeout=max(0.1, deadline - time.monotonic()))
            except TimeoutError:
                break
            if isinstance(raw, str):
                msg = json.loads(raw)
                if msg.get("op") == "serverInfo":
                    out["server"] = msg.get("name")
                elif msg.get("op") == "advertise":
                    new = []
                    for ch in msg.get("channels", []):
                        channels[ch["topic"]] = ch
                        out["advertised"].append(ch["topic"])
                        if ch["topic"] in args.topics and ch["topic"] not in out["decoded"]:
                            new.append(ch)
                    subs = []
                    for ch in new:
                        sid = len(subscribed) + 1
                        subscribed[sid] = ch
                        subs.append({"id": sid, "channelId": ch["id"]})
                    if subs:
                        ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
                continue
            if not raw or raw[0] != MESSAGE_DATA:
                continue
            sid, log_time = struct.unpack_from("<IQ", raw, 1)
            ch = subscribed.get(sid)
            if ch is None or ch["topic"] in out["decoded"]:
                continue
            info = describe(ch.get("schemaName", ""), bytes(raw[13:]))
            info["schema"] = ch.get("schemaName")
            info["encoding"] = ch.get("encoding")
            info["log_time_ns"] = log_time
            out["decoded"][ch["topic"]] = info
    out["advertised"] = sorted(set(out["advertised"]))
    print(json.dumps(out))
    return 0 if len(out["decoded"]) == len(args.topics) else 1


if __name__ == "__main__":
    sys.exit(main())
