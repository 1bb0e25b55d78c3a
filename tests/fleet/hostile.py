"""Hostile Parquet files for the fleet's tests: a decompression bomb built from a valid batch.

A Parquet data page says how large it is once decompressed; the reader allocates that much
and decompresses into it before it counts the page's values. :func:`decompression_bomb`
replaces the last column's page of a valid batch by one that says, and holds, ``size``
bytes of zeros, gzip-compressed (about 1,000 to 1): a 1 MB upload that takes 1 GiB to
decode. Its footer says the column's true sizes or, with ``lie=True``, the original ones
(a check of the footer alone then passes). The Thrift structures are read and written with
fastparquet's; only the two sizes of one column are spliced into the original footer.
"""

from __future__ import annotations

import io
import struct
import zlib

import pyarrow.parquet as pq
from fastparquet import cencoding

from raccon.fleet.local import synthetic_batch


def _varint(v: int) -> bytes:
    out = bytearray()
    while True:
        b, v = v & 0x7F, v >> 7
        if not v:
            out.append(b)
            return bytes(out)
        out.append(b | 0x80)


def _i64_field(v: int) -> bytes:
    """A Thrift compact-protocol i64 field one id after the previous one (zigzag varint)."""
    return b"\x16" + _varint(v << 1)


def _gzip_zeros(n: int, chunk: int = 1 << 20) -> bytes:
    c = zlib.compressobj(9, zlib.DEFLATED, 31)
    zeros, out, left = bytes(chunk), [], n
    while left:
        k = min(chunk, left)
        out.append(c.compress(zeros[:k]))
        left -= k
    out.append(c.flush())
    return b"".join(out)


def decompression_bomb(vehicle_id: str, size: int = 1 << 30, *, lie: bool = False,
                       rows: int = 300) -> tuple[str, bytes]:
    """``(batch id, bytes)`` of a batch whose last column's page decompresses to ``size``."""
    batch_id, data = synthetic_batch(vehicle_id, rows=rows)
    buf = io.BytesIO()
    # version 1 data pages: the levels inside the compressed part, so that the page is one
    # gzip stream (pyarrow 27 writes version 2 pages, levels uncompressed before the values)
    pq.write_table(pq.read_table(io.BytesIO(data)), buf, compression="gzip",
                   use_dictionary=False, data_page_version="1.0")
    data = buf.getvalue()
    n = len(data)
    footer_len = struct.unpack("<i", data[-8:-4])[0]
    start = n - 8 - footer_len
    footer = data[start:n - 8]
    meta = cencoding.from_buffer(footer, "FileMetaData").row_groups[0].columns[-1].meta_data
    off, comp, uncomp = meta.data_page_offset, meta.total_compressed_size, \
        meta.total_uncompressed_size
    assert off + comp == start, "the last column chunk must end at the footer"
    page = cencoding.from_buffer(data[off:off + comp], "PageHeader")
    payload = _gzip_zeros(size)
    page.uncompressed_page_size = size
    page.compressed_page_size = len(payload)
    header = bytes(page.to_bytes())
    chunk = header + payload
    sizes = _i64_field(uncomp) + _i64_field(comp)
    at = footer.rindex(sizes)
    new_sizes = _i64_field(uncomp if lie else len(header) + size) + _i64_field(len(chunk))
    new_footer = footer[:at] + new_sizes + footer[at + len(sizes):]
    return batch_id, (data[:off] + chunk + new_footer + struct.pack("<i", len(new_footer))
                      + b"PAR1")
