"""Damage a real recording the way a bad disk or a bad copy does, for the readers' tests. The
chunk is located through mcap's own chunk indexes (the file's summary)."""
from __future__ import annotations

from pathlib import Path


def chunk_indexes(path) -> list:
    """The file's ChunkIndex records, in file order."""
    from mcap.reader import SeekingReader

    with open(path, "rb") as f:
        return sorted(SeekingReader(f).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)


def _crc_at(index) -> int:
    # Chunk record: opcode (1), length, message start and end time, uncompressed size (8 each), CRC.
    return index.chunk_start_offset + 1 + 4 * 8


def corrupt_chunk(path, out, k: int):
    """Copy `path` to `out` with 8 bytes in the middle of chunk k's (compressed) records
    inverted. Returns chunk k's ChunkIndex."""
    index = chunk_indexes(path)[k]
    records_at = _crc_at(index) + 4 + 4 + len(index.compression) + 8  # CRC, compression, records length
    mid = records_at + index.compressed_size // 2
    data = bytearray(Path(path).read_bytes())
    data[mid:mid + 8] = bytes(b ^ 0xFF for b in data[mid:mid + 8])
    Path(out).write_bytes(bytes(data))
    return index


def set_chunk_crc(path, out, k: int, crc: int):
    """Copy `path` to `out` with chunk k's stored CRC set to `crc`. Returns its ChunkIndex."""
    index = chunk_indexes(path)[k]
    data = bytearray(Path(path).read_bytes())
    data[_crc_at(index):_crc_at(index) + 4] = crc.to_bytes(4, "little")
    Path(out).write_bytes(bytes(data))
    return index
