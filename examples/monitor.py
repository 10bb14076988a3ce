#!/usr/bin/env python3
"""Watch a running diver pipeline from Python over zenoh.

Needs only PyPI packages: `pip install eclipse-zenoh numpy safetensors`.
Connects to the bridge's endpoint, subscribes to `diver/**`, and prints each message's topic,
header (from the JSON attachment) and its tensors' names, dtypes and shapes.

    python3 examples/monitor.py --connect tcp/127.0.0.1:7447 --count 10
"""
import argparse
import json
import sys
import threading

import zenoh
from safetensors.numpy import load as load_safetensors


def decode(sample):
    """Returns (topic, header dict, {name: ndarray} or a JSON object)."""
    topic = str(sample.key_expr).removeprefix("diver/")
    header = {}
    if sample.attachment is not None:
        header = json.loads(sample.attachment.to_bytes())
    encoding = str(sample.encoding)
    payload = sample.payload.to_bytes()
    if encoding.startswith("application/json"):
        return topic, header, json.loads(payload)
    if "safetensors:" in encoding:
        return topic, header, load_safetensors(payload)
    raise ValueError(f"unknown encoding {encoding!r} on {topic}")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--connect", default="tcp/127.0.0.1:7447")
    ap.add_argument("--count", type=int, default=0, help="exit after N messages (0 = forever)")
    ap.add_argument("--timeout", type=float, default=0, help="give up after T seconds (0 = never)")
    args = ap.parse_args()

    conf = zenoh.Config.from_json5(json.dumps({
        "mode": "peer",
        "connect": {"endpoints": [args.connect]},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
    }))
    done = threading.Event()
    seen = [0]

    def on_sample(sample):
        try:
            topic, header, body = decode(sample)
        except Exception as e:  # keep watching; report what could not be decoded
            print(f"undecodable sample on {sample.key_expr}: {e}", flush=True)
            return
        if isinstance(body, dict) and all(hasattr(v, "shape") for v in body.values()):
            desc = ", ".join(f"{k} {v.dtype} {list(v.shape)}" for k, v in sorted(body.items()))
        else:
            desc = f"json {json.dumps(body)[:120]}"
        print(f"{topic} seq={header.get('seq')} frame={header.get('frame_id')}: {desc}", flush=True)
        seen[0] += 1
        if args.count and seen[0] >= args.count:
            done.set()

    with zenoh.open(conf) as session:
        sub = session.declare_subscriber("diver/**", on_sample)
        ok = done.wait(args.timeout if args.timeout > 0 else None)
        sub.undeclare()
    if args.count and not ok:
        print(f"timed out after {seen[0]} of {args.count} messages", file=sys.stderr)
        sys.exit(1)


if __name__ == "__main__":
    main()
