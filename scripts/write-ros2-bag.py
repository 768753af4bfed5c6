#!/usr/bin/env python3
"""Writes a ROS 2 bag (MCAP, CDR) of image files with the independent Python writer
(PyPI `mcap` + `mcap-ros2-support`): one `sensor_msgs/msg/Image` or
`sensor_msgs/msg/CompressedImage` topic per option, the messages of all topics interleaved in
stamp order as a recorder writes them. Frame i of every topic is stamped
STAMP0 + i * PERIOD (header stamp and log time).

  write-ros2-bag.py OUT.mcap --raw /camera/image_raw rgb8 FRAMES_DIR... \
                             --compressed /camera/image_raw/compressed JPEG_DIR...

--raw reads binary PPM (P6, for rgb8 bgr8 rgba8 bgra8) or PGM (P5, for mono8) files;
--compressed copies JPEG / PNG files verbatim (format "jpeg" / "png"). Files are taken in
file-name order, folder after folder. Another --raw encoding name (e.g. 16UC1) carries a PPM's
bytes under that name, to test readers' refusals. With --index-from-name a frame is stamped
STAMP0 + N * PERIOD, N the number its file name holds (00017.ppm: 17), so that files left out
of a folder are frames the camera took and the recording lost: gaps in the stamps.
"""

import argparse
import os
import sys

try:
    from mcap_ros2.writer import Writer
except ImportError:
    sys.exit("write-ros2-bag.py: needs the Python packages mcap and mcap-ros2-support "
             "(pip install mcap mcap-ros2-support)")

HEADER = """================================================================================
MSG: std_msgs/Header
builtin_interfaces/Time stamp
string frame_id
================================================================================
MSG: builtin_interfaces/Time
int32 sec
uint32 nanosec
"""
IMAGE = """std_msgs/Header header
uint32 height
uint32 width
string encoding
uint8 is_bigendian
uint32 step
uint8[] data
""" + HEADER
COMPRESSED = """std_msgs/Header header
string format
uint8[] data
""" + HEADER


def files(dirs, exts):
    out = []
    for d in dirs:
        out += [os.path.join(d, f) for f in sorted(os.listdir(d)) if f.lower().endswith(exts)]
    if not out:
        sys.exit(f"write-ros2-bag.py: no {'/'.join(exts)} files in {dirs}")
    return out


def read_pnm(path):
    """(magic, width, height, pixels) of a binary PPM/PGM with maxval 255."""
    with open(path, "rb") as f:
        data = f.read()
    fields, pos = [], 0
    while len(fields) < 4:
        while data[pos:pos + 1].isspace():
            pos += 1
        if data[pos:pos + 1] == b"#":
            pos = data.index(b"\n", pos) + 1
            continue
        end = pos
        while not data[end:end + 1].isspace():
            end += 1
        fields.append(data[pos:end])
        pos = end
    magic, w, h, maxval = fields[0], int(fields[1]), int(fields[2]), int(fields[3])
    if magic not in (b"P5", b"P6") or maxval != 255:
        sys.exit(f"write-ros2-bag.py: {path}: not an 8-bit binary PPM/PGM")
    pixels = data[pos + 1:]
    return magic, w, h, pixels


def name_index(path):
    """The number a file's name holds (00017.ppm: 17)."""
    digits = "".join(c for c in os.path.splitext(os.path.basename(path))[0] if c.isdigit())
    if not digits:
        sys.exit(f"write-ros2-bag.py: --index-from-name: {path} holds no number")
    return int(digits)


def raw_message(path, encoding, stamp):
    magic, w, h, px = read_pnm(path)
    want = b"P5" if encoding == "mono8" else b"P6"
    if magic != want and encoding in ("rgb8", "bgr8", "rgba8", "bgra8", "mono8"):
        sys.exit(f"write-ros2-bag.py: {path}: {encoding} needs a {want.decode()} file")
    if encoding not in ("bgr8", "rgba8", "bgra8"):
        data = px
    else:
        r, g, b = px[0::3], px[1::3], px[2::3]
        n = w * h
        channels = {"bgr8": (b, g, r), "rgba8": (r, g, b, b"\xff" * n),
                    "bgra8": (b, g, r, b"\xff" * n)}[encoding]
        out = bytearray(n * len(channels))
        for i, c in enumerate(channels):
            out[i::len(channels)] = c
        data = bytes(out)
    bpp = len(data) // (w * h)
    return {"header": stamp, "height": h, "width": w, "encoding": encoding,
            "is_bigendian": 0, "step": w * bpp, "data": data}


def compressed_message(path, stamp):
    with open(path, "rb") as f:
        data = f.read()
    fmt = "png" if path.lower().endswith(".png") else "jpeg"
    return {"header": stamp, "format": fmt, "data": data}


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("out")
    ap.add_argument("--raw", nargs="+", action="append", default=[], metavar="TOPIC ENCODING DIR",
                    help="an Image topic: topic, encoding (rgb8 bgr8 rgba8 bgra8 mono8), folders")
    ap.add_argument("--compressed", nargs="+", action="append", default=[], metavar="TOPIC DIR",
                    help="a CompressedImage topic: topic, folders of JPEG/PNG files")
    ap.add_argument("--stamp0", type=float, default=1_700_000_000.0, help="first stamp (s)")
    ap.add_argument("--period", type=float, default=0.1, help="seconds between frames")
    ap.add_argument("--index-from-name", action="store_true",
                    help="stamp each frame by the number in its file name, not its position")
    a = ap.parse_args()
    topics = []
    for spec in a.raw:
        if len(spec) < 3:
            sys.exit("write-ros2-bag.py: --raw TOPIC ENCODING DIR... (rgb8 bgr8 rgba8 bgra8 mono8)")
        ext = (".pgm",) if spec[1] == "mono8" else (".ppm",)
        topics.append(("raw", spec[0], spec[1], files(spec[2:], ext)))
    for spec in a.compressed:
        if len(spec) < 2:
            sys.exit("write-ros2-bag.py: --compressed TOPIC DIR...")
        topics.append(("compressed", spec[0], None, files(spec[1:], (".jpg", ".jpeg", ".png"))))
    if not topics:
        sys.exit("write-ros2-bag.py: give at least one --raw or --compressed topic")
    with open(a.out, "wb") as f:
        w = Writer(f)
        image = w.register_msgdef("sensor_msgs/msg/Image", IMAGE)
        compressed = w.register_msgdef("sensor_msgs/msg/CompressedImage", COMPRESSED)
        n = max(len(t[3]) for t in topics)
        for i in range(n):
            for kind, topic, enc, paths in topics:
                if i >= len(paths):
                    continue
                k = name_index(paths[i]) if a.index_from_name else i
                ns = int(round(a.stamp0 * 1e9)) + int(round(k * a.period * 1e9))
                stamp = {"stamp": {"sec": ns // 1_000_000_000, "nanosec": ns % 1_000_000_000},
                         "frame_id": "camera"}
                if kind == "raw":
                    w.write_message(topic, image, raw_message(paths[i], enc, stamp), ns, ns, i)
                else:
                    w.write_message(topic, compressed, compressed_message(paths[i], stamp), ns, ns, i)
        w.finish()
    print(f"{a.out}: {len(topics)} topics, {sum(len(t[3]) for t in topics)} messages")


if __name__ == "__main__":
    main()
