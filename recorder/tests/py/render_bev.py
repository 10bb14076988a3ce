#!/usr/bin/env python3
"""Draws one bird's-eye frame of a diver session from its recorded Foxglove channels
(/viz/w<k>/scene, /plan, /lanes and /tf), numpy only, and writes a PNG.

usage: render_bev.py FILE OUT.png [WORLD] [FRACTION]   (FRACTION of the session, default 0.5)
"""
import math
import struct
import sys
import zlib

import numpy as np
from mcap.reader import make_reader
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform

SIZE, PX_PER_M = 640, 8.0  # 80 m x 80 m around the ego, x forward = up


def write_png(path, rgb):
    h, w, _ = rgb.shape
    raw = b"".join(b"\0" + rgb[y].tobytes() for y in range(h))

    def chunk(tag, data):
        return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data) & 0xFFFFFFFF)

    with open(path, "wb") as f:
        f.write(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0))
                + chunk(b"IDAT", zlib.compress(raw, 9)) + chunk(b"IEND", b""))


def quat_yaw(q):
    return 2.0 * math.atan2(q.z, q.w)


def to_px(x, y):
    """Ego frame (x forward, y left) -> pixel (col, row); the ego sits at 3/4 height."""
    return SIZE / 2 - y * PX_PER_M, SIZE * 0.75 - x * PX_PER_M


def draw_line(img, pts, color, width):
    r = max(1, int(round(width * PX_PER_M / 2)))
    for (x0, y0), (x1, y1) in zip(pts[:-1], pts[1:]):
        c0, r0 = to_px(x0, y0)
        c1, r1 = to_px(x1, y1)
        n = int(max(abs(c1 - c0), abs(r1 - r0)) * 2) + 1
        for t in np.linspace(0.0, 1.0, n):
            c, rr = int(c0 + t * (c1 - c0)), int(r0 + t * (r1 - r0))
            img[max(rr - r, 0):max(rr + r, 0), max(c - r, 0):max(c + r, 0)] = color


def fill_box(img, x, y, yaw, length, width, color):
    cols, rows = np.meshgrid(np.arange(SIZE), np.arange(SIZE))
    ex = (SIZE * 0.75 - rows) / PX_PER_M - x
    ey = (SIZE / 2 - cols) / PX_PER_M - y
    lx = ex * math.cos(yaw) + ey * math.sin(yaw)
    ly = -ex * math.sin(yaw) + ey * math.cos(yaw)
    img[(abs(lx) <= length / 2) & (abs(ly) <= width / 2)] = color


def rgb(c):
    return np.array([c.r * 255, c.g * 255, c.b * 255], dtype=np.uint8)


def main():
    path, out = sys.argv[1], sys.argv[2]
    world = int(sys.argv[3]) if len(sys.argv) > 3 else 0
    fraction = float(sys.argv[4]) if len(sys.argv) > 4 else 0.5
    topics = {f"/viz/w{world}/{k}" for k in ("scene", "plan", "lanes")} | {"/tf"}
    msgs = []
    with open(path, "rb") as f:
        for _s, ch, m in make_reader(f).iter_messages(topics=sorted(topics)):
            msgs.append((m.log_time, ch.topic, m.data))
    assert msgs, f"no Foxglove channels of world {world}"
    t0, t1 = msgs[0][0], msgs[-1][0]
    when = t0 + (t1 - t0) * fraction
    latest, tf_hist = {}, []
    ego = f"ego{world}"
    for t, topic, data in msgs:
        if topic == "/tf":
            tf = FrameTransform.FromString(data)
            if tf.child_frame_id == ego:
                tf_hist.append((t, tf.translation.x, tf.translation.y, quat_yaw(tf.rotation)))
        if t <= when:
            latest[topic] = (t, data)
    pose_at = lambda t: [p for p in tf_hist if p[0] <= t][-1][1:]
    now = pose_at(latest[f"/viz/w{world}/scene"][0])

    def ego_now(t):
        """Maps ego-frame points stamped at time t into the current ego frame."""
        px, py, pyaw = pose_at(t)
        cx, cy, cyaw = now

        def f(x, y):
            wx = px + x * math.cos(pyaw) - y * math.sin(pyaw)
            wy = py + x * math.sin(pyaw) + y * math.cos(pyaw)
            dx, dy = wx - cx, wy - cy
            return dx * math.cos(cyaw) + dy * math.sin(cyaw), -dx * math.sin(cyaw) + dy * math.cos(cyaw)
        return f

    img = np.full((SIZE, SIZE, 3), 28, dtype=np.uint8)
    for key in ("lanes", "scene", "plan"):
        topic = f"/viz/w{world}/{key}"
        if topic not in latest:
            continue
        t, data = latest[topic]
        xf = ego_now(t)
        for e in SceneUpdate.FromString(data).entities:
            for cube in e.cubes:
                x, y = xf(cube.pose.position.x, cube.pose.position.y)
                yaw = quat_yaw(cube.pose.orientation) + (pose_at(t)[2] - now[2])
                fill_box(img, x, y, yaw, cube.size.x, cube.size.y, rgb(cube.color))
            for line in e.lines:
                pts = [xf(p.x, p.y) for p in line.points]
                draw_line(img, pts, rgb(line.color), max(line.thickness, 0.15))
    write_png(out, img)
    print(f"wrote {out}: world {world} at {(when - t0) * 1e-9:.2f} s of {(t1 - t0) * 1e-9:.2f} s")


if __name__ == "__main__":
    main()
