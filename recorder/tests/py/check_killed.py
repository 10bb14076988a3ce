#!/usr/bin/env python3
"""Reads an unfinished (killed) diver session.mcap with mcap's NonSeekingReader, which needs
no summary, and prints {"channels": {topic: count}, "error": <why reading stopped or null>}.

pip install mcap
"""
import json
import sys

from mcap.reader import NonSeekingReader


def main() -> int:
    counts, error = {}, None
    with open(sys.argv[1], "rb") as f:
        reader = NonSeekingReader(f, validate_crcs=True)
        try:
            for _schema, channel, _message in reader.iter_messages(log_time_order=False):
                counts[channel.topic] = counts.get(channel.topic, 0) + 1
        except Exception as e:  # the killed tail: an unfinished chunk or no footer
            error = f"{type(e).__name__}: {e}"
    print(json.dumps({"channels": counts, "error": error}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
