"""TFRecord files without TensorFlow: a streaming, CRC-checking reader and a writer.

Framing of each record: uint64 LE length N, uint32 LE masked CRC32C of those 8 bytes, N payload
bytes, uint32 LE masked CRC32C of the payload. A file whose first two bytes are the GZIP magic
(0x1f 0x8b) is read through `gzip`. The reader holds one record at a time: memory stays bounded by
the largest record, whatever the file size.

Every problem is a `FormatError` whose message starts with "<file>: record <k>:" (k counts from 0,
the record being read when the problem showed up).
"""

from __future__ import annotations

import contextlib
import gzip
import os
import struct
import tempfile
import zlib
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import BinaryIO

from m2i_sim.errors import FormatError
from m2i_sim.scenario.womd.crc32c import crc32c, masked_crc32c

__all__ = ["DEFAULT_MAX_RECORD_BYTES", "GZIP_MAGIC", "crc32c", "iter_tfrecord", "masked_crc32c",
           "write_tfrecord"]

GZIP_MAGIC = b"\x1f\x8b"
DEFAULT_MAX_RECORD_BYTES = 1 << 30  # 1 GiB: larger lengths are damage, not data (WOMD records are ~1 MB)
_HEADER = struct.Struct("<QI")  # length, masked CRC of the length
_FOOTER = struct.Struct("<I")  # masked CRC of the payload


def _read_exact(stream: BinaryIO, size: int) -> bytes:
    """Up to `size` bytes; fewer only at the end of the stream."""
    data = stream.read(size)
    if len(data) == size or not data:
        return data
    pieces = [data]
    got = len(data)
    while got < size:
        more = stream.read(size - got)
        if not more:
            break
        pieces.append(more)
        got += len(more)
    return b"".join(pieces)


def _is_gzip(path: Path) -> bool:
    with open(path, "rb") as raw:
        return raw.read(2) == GZIP_MAGIC


def iter_tfrecord(path: Path, *, max_record_bytes: int = DEFAULT_MAX_RECORD_BYTES,
                  verify: bool = True) -> Iterator[bytes]:
    """Yield the payload of each record of the TFRecord file `path` (plain or GZIP), in order.

    `verify=False` skips the CRC checks (framing is still checked). Raises `FormatError` for an
    empty file, a truncated header or payload, a CRC mismatch, a length above `max_record_bytes`
    (or, for a plain file, beyond its end) and for a damaged GZIP stream.
    """
    path = Path(path)
    name = str(path)
    try:
        compressed = _is_gzip(path)
        size_on_disk = path.stat().st_size
    except OSError as err:
        raise FormatError(f"{name}: cannot open ({err.strerror or err})") from err
    index = 0
    offset = 0  # position of the current record in the (decompressed) stream
    try:
        with contextlib.ExitStack() as stack:
            stream: BinaryIO = stack.enter_context(open(path, "rb"))
            if compressed:
                stream = stack.enter_context(gzip.GzipFile(fileobj=stream, mode="rb"))  # type: ignore[arg-type]
            while True:
                header = _read_exact(stream, _HEADER.size)
                if not header:
                    if index == 0:
                        raise FormatError(f"{name}: record 0: empty file, no TFRecord records")
                    return
                if len(header) < _HEADER.size:
                    raise FormatError(f"{name}: record {index}: truncated header ({len(header)} of "
                                      f"{_HEADER.size} bytes at byte {offset})")
                length, length_crc = _HEADER.unpack(header)
                if verify and masked_crc32c(header[:8]) != length_crc:
                    raise FormatError(f"{name}: record {index}: length CRC mismatch at byte {offset} "
                                      f"(damaged length, or not a TFRecord file)")
                room = size_on_disk - offset - _HEADER.size - _FOOTER.size
                if length > max_record_bytes or (not compressed and length > room):
                    limit = f"{room} bytes left in the file" if not compressed and length > room else \
                        f"the limit of {max_record_bytes} bytes"
                    raise FormatError(f"{name}: record {index}: length {length} exceeds {limit}")
                payload = _read_exact(stream, length)
                footer = _read_exact(stream, _FOOTER.size)
                if len(payload) < length or len(footer) < _FOOTER.size:
                    raise FormatError(f"{name}: record {index}: truncated payload (expected {length} "
                                      f"bytes and a 4-byte CRC, got {len(payload) + len(footer)} bytes)")
                if verify and masked_crc32c(payload) != _FOOTER.unpack(footer)[0]:
                    raise FormatError(f"{name}: record {index}: payload CRC mismatch (damaged data)")
                yield payload
                index += 1
                offset += _HEADER.size + length + _FOOTER.size
    except (OSError, EOFError, zlib.error) as err:  # gzip.BadGzipFile is an OSError
        raise FormatError(f"{name}: record {index}: unreadable {'GZIP ' if compressed else ''}data "
                          f"({type(err).__name__}: {err})") from err


def encode_record(payload: bytes) -> bytes:
    """One record's bytes: header, payload, footer."""
    length = struct.pack("<Q", len(payload))
    return length + struct.pack("<I", masked_crc32c(length)) + payload + _FOOTER.pack(masked_crc32c(payload))


def write_tfrecord(path: Path, payloads: Iterable[bytes], *, compress: bool = False) -> int:
    """Write `payloads` as a TFRecord file (GZIP'd when `compress`); returns the record count.

    The file appears atomically: it is written next to `path` and renamed when complete.
    """
    path = Path(path)
    fd, tmp_name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    count = 0
    try:
        with os.fdopen(fd, "wb") as raw:
            sink = (gzip.GzipFile(filename="", fileobj=raw, mode="wb", mtime=0) if compress
                    else contextlib.nullcontext(raw))
            with sink as out:
                for payload in payloads:
                    out.write(encode_record(bytes(payload)))
                    count += 1
        os.chmod(tmp_name, 0o644)  # mkstemp's 0600 is for the scratch file, not the result
        os.replace(tmp_name, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp_name)
        raise
    return count
