#!/usr/bin/env python3
"""Copies the first episodes of a learner transition log.

usage: cut_log.py IN_LOG OUT_LOG EPISODES

Writes the 16-byte header and every record before the first one of episode
EPISODES or later. Layout (processes/learner/src/log.rs): header = magic
"TLTRANS\\0", u32 version, u32 reserved; record = u32 length, u32 crc32 of the
body, body; the body is bincode-2 (standard config, varint integers) of
LogRecord {source: u32, seq: u64, episode: u64, ...}.
"""
import struct
import sys

HEADER_LEN = 16
MAGIC = b"TLTRANS\0"


def varint(buf, off):
    """Decodes one bincode-2 varint integer at off; returns (value, next offset)."""
    b = buf[off]
    if b < 251:
        return b, off + 1
    width = {251: 2, 252: 4, 253: 8}.get(b)
    if width is None:
        raise ValueError(f"bad varint tag {b} at {off}")
    return int.from_bytes(buf[off + 1 : off + 1 + width], "little"), off + 1 + width


def main():
    if len(sys.argv) != 4:
        sys.exit(__doc__)
    src, dst, episodes = sys.argv[1], sys.argv[2], int(sys.argv[3])
    data = open(src, "rb").read()
    if data[:8] != MAGIC:
        sys.exit(f"{src}: not a transition log")
    off, kept = HEADER_LEN, 0
    while off + 8 <= len(data):
        (length,) = struct.unpack_from("<I", data, off)
        body = data[off + 8 : off + 8 + length]
        if len(body) < length:
            break
        _, p = varint(body, 0)  # source
        _, p = varint(body, p)  # seq
        episode, _ = varint(body, p)
        if episode >= episodes:
            break
        off += 8 + length
        kept += 1
    open(dst, "wb").write(data[:off])
    print(f"{dst}: {kept} records of episodes < {episodes}")


if __name__ == "__main__":
    main()
