#!/usr/bin/env python3
"""The seqs of a dejavu map file's place records, in file order (docs/MAPFILE.md: versions 3
and 4's tagged entries, the session and link entries skipped, and versions 1-2's untagged
records), read without dejavu itself, as the scripts' independent check of what the mapper
stored. A torn or corrupt tail ends the listing (what the mapper would cut); a missing file has
no records.

  scripts/map_seqs.py FILE            one seq per line
  scripts/map_seqs.py FILE --check N  "records R lost L duplicated D unexpected U ordered B"
                                      against the seqs 0..N-1
  scripts/map_seqs.py FILE --count    the number of place records
  scripts/map_seqs.py FILE --links    the number of link entries (version 4)
"""
import os
import struct
import sys


def entries(path):
    """(place seqs, link count) of the map file at path."""
    if not os.path.exists(path):
        return [], 0
    data = open(path, "rb").read()
    if len(data) < 24 or data[:8] != b"DJVUMAP\0":
        raise SystemExit(f"{path}: not a dejavu map file")
    version, h, _dim, r = struct.unpack_from("<IIII", data, 8)
    out = []
    links = 0
    at = h
    if version < 3:
        while at + r <= len(data):
            out.append(struct.unpack_from("<Q", data, at)[0])
            at += r
        return out, links
    while at + 4 <= len(data):
        tag = data[at:at + 4]
        if tag == b"DJPL":
            if at + r > len(data):
                break
            out.append(struct.unpack_from("<Q", data, at + 8)[0])
            at += r
        elif tag == b"DJSS":
            if at + 26 > len(data):
                break
            (n,) = struct.unpack_from("<H", data, at + 24)
            at += 30 + n
        elif tag == b"DJLK" and version >= 4:
            # tag, seq, linked seq, CRC-32C
            if at + 24 > len(data):
                break
            links += 1
            at += 24
        else:
            break
    return out, links


def seqs(path):
    return entries(path)[0]


def main():
    if len(sys.argv) < 2:
        raise SystemExit(__doc__)
    s, links = entries(sys.argv[1])
    if "--links" in sys.argv:
        print(links)
    elif "--count" in sys.argv:
        print(len(s))
    elif "--check" in sys.argv:
        n = int(sys.argv[sys.argv.index("--check") + 1])
        want = set(range(n))
        print(f"records {len(s)} lost {len(want - set(s))} duplicated {len(s) - len(set(s))} "
              f"unexpected {len(set(s) - want)} ordered {s == sorted(s)}")
    else:
        print("\n".join(map(str, s)))


if __name__ == "__main__":
    main()
