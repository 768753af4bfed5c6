"""Drives ``dejavu_client`` against a live pipeline for ``tests/tests/python_client.rs``, which
compares what it writes with what the Rust ``dejavu-client`` sees. Output is one record per
line, space-separated; a distance is its f32 bits in hex (exact comparison).

    pipeline_check.py closures CONFIG OUT
        Connects (closures and acks), prints ``ready``, collects closures until stdin closes.
        Lines: ``closure QUERY_SEQ MATCH_SEQ|none STATUS DISTANCE LAYER``.
    pipeline_check.py queries CONFIG DESCRIPTOR.f32 SEQ[,SEQ...] OUT
        Statistics, ``query_seq`` of each SEQ, ``query_descriptor`` of the little-endian f32
        file, and the errors: an unknown seq, a descriptor of the wrong length, a pipeline
        nobody serves (a timeout). Lines: ``stats KEY=VALUE...``, ``stages NAME,...``,
        ``query_seq SEQ MATCH:DISTANCE...``, ``query_descriptor MATCH:DISTANCE...``,
        ``refused WHAT STATUS STATUS_NAME|MESSAGE``, ``timeout MESSAGE``.
"""

import select
import struct
import sys
import tempfile
from pathlib import Path

import numpy as np

from dejavu_client import Client, DejavuError, QueryRefused, QueryTimeout

K = 5


def bits(x: float) -> str:
    return f"{struct.unpack('<I', struct.pack('<f', x))[0]:08x}"


def closures(config: str, out: str) -> None:
    client = Client(config, acks=True)
    got = []
    print("ready", flush=True)
    while True:
        client.wait(0.2)
        got.extend(client.closures())
        client.acks()
        readable, _, _ = select.select([sys.stdin], [], [], 0)
        if readable and sys.stdin.readline() == "":
            break
    got.extend(client.closures())
    lines = [
        f"closure {c.query_seq} {'none' if c.match_seq is None else c.match_seq} {c.status} "
        f"{bits(c.distance)} {c.layer}"
        for c in got
    ]
    Path(out).write_text("".join(line + "\n" for line in lines), encoding="utf-8")


def matches(reply) -> str:
    return " ".join(f"{m.seq}:{bits(m.distance)}" for m in reply.matches)


def refused(what: str, call) -> str:
    try:
        call()
    except QueryRefused as e:
        assert isinstance(e, DejavuError)
        return f"refused {what} {e.status} {e.status_name}|{e.message}"
    raise AssertionError(f"{what}: the mapper answered a query it must refuse")


def queries(config: str, descriptor: str, seqs: str, out: str) -> None:
    client = Client(config, closures=False)
    r = client.stats()
    s = r.stats
    d = np.fromfile(descriptor, dtype="<f4")
    lines = [
        f"stats frames={s.frames} dim={s.dim} first_seq={s.first_seq} last_seq={s.last_seq} "
        f"model={s.model} layer={s.layer}",
        "stages " + ",".join(st.stage for st in r.stages),
    ]
    lines += [f"query_seq {q} {matches(client.query_seq(int(q), K))}" for q in seqs.split(",")]
    lines.append(f"query_descriptor {matches(client.query_descriptor(d, K))}")
    lines.append(refused("unknown_seq", lambda: client.query_seq(123_456_789, K)))
    lines.append(refused("wrong_dim", lambda: client.query_descriptor(d[:7], K)))
    # a prefix no mapper serves: the query times out with a message naming the prefix (the
    # test's config names its iceoryx2 file by an absolute path)
    prefix = client.config.prefix
    text = Path(config).read_text(encoding="utf-8")
    with tempfile.TemporaryDirectory() as tmp:
        other = Path(tmp) / "nobody.toml"
        other.write_text(
            text.replace(f'prefix = "{prefix}"', f'prefix = "{prefix}-nobody"'), encoding="utf-8"
        )
        with Client(other, closures=False) as nobody:
            try:
                nobody.stats(timeout=0.3)
                raise AssertionError("a prefix nobody serves answered")
            except QueryTimeout as e:
                lines.append(f"timeout {e}")
    Path(out).write_text("".join(line + "\n" for line in lines), encoding="utf-8")


def main(argv: list) -> int:
    if len(argv) == 3 and argv[0] == "closures":
        closures(argv[1], argv[2])
    elif len(argv) == 5 and argv[0] == "queries":
        queries(*argv[1:])
    else:
        print(__doc__, file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
