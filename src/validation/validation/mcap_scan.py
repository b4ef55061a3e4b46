"""Reading an MCAP file record by record, past damage.

Each record is checked as it is read: a chunk must decompress, its records parse and
its CRC-32 match; schema, channel, metadata and message index records must parse with
inner lengths that add up to the record's length.  A record that does not is the start
of a damaged region; as a damaged length or opcode hides where the next record starts,
the scan resynchronises on the next position where a whole record parses.  A damaged
header field that the CRC shows did not touch the chunk's data (opcode, lengths, sizes,
the CRC field itself) is read past.  The message index records that follow a damaged
chunk say what it held.  No rclpy import.
"""
from __future__ import annotations

import mmap
import re
import struct
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from validation.bag_metadata import MCAP_MAGIC

_U16, _U32, _U64 = struct.Struct("<H"), struct.Struct("<I"), struct.Struct("<Q")
_CHUNK_FIELDS = struct.Struct("<QQQII")    # start, end, uncompressed size, crc, compression length
_MSG_FIELDS = struct.Struct("<HIQ")        # channel, sequence, log time
# Where a record may start: opcode then a length below 2**40 (bags are far smaller).
_CANDIDATE = re.compile(rb"(?=[\x03\x04\x06\x07\x0c].{5}\x00\x00\x00)", re.S)
_COMPRESSIONS = (b"", b"zstd", b"lz4")


class _Bad(Exception):
    """A record does not parse; ``extent``: where the next record starts if still known."""

    def __init__(self, why: str, extent: int | None = None, times=None):
        super().__init__(why)
        self.extent, self.times = extent, times



@dataclass
class SoundChunk:
    offset: int
    compression: str
    data: bytes          # compressed records, as in the file
    usize: int
    crc: int
    msgs: np.ndarray     # (k, 3) int64: channel id, log time (ns), offset in the records
    end: int = 0         # end of the record in the file
    mended: str = ""     # a damaged header field read past (opcode, a length, the CRC)


@dataclass
class DamagedRegion:
    offset: int
    end: int
    why: str
    times: tuple | None = None       # (start, end) ns from a chunk header that still parsed
    indexes: dict = field(default_factory=dict)   # channel id -> [log times]


@dataclass
class Salvage:
    schemas: dict = field(default_factory=dict)
    channels: dict = field(default_factory=dict)
    metadata: list = field(default_factory=list)
    chunks: list = field(default_factory=list)
    loose: list = field(default_factory=list)      # messages outside chunks: (cid, log, pub, seq, data)
    lost: list = field(default_factory=list)
    mended: list = field(default_factory=list)     # what was damaged but lost nothing


# --- record parsers (buffer, start of the body, end of the body) ------------------------------

def _string(buf, p: int, end: int):
    n = _U32.unpack_from(buf, p)[0]
    q = p + 4 + n
    if q > end:
        raise _Bad("string overruns its record")
    try:
        return bytes(buf[p + 4:q]).decode("utf8"), q
    except UnicodeDecodeError:
        raise _Bad("string is not UTF-8") from None


def _string_map(buf, p: int, end: int):
    stop = p + 4 + _U32.unpack_from(buf, p)[0]
    if stop > end:
        raise _Bad("map overruns its record")
    out, q = {}, p + 4
    while q < stop:
        k, q = _string(buf, q, stop)
        v, q = _string(buf, q, stop)
        out[k] = v
    return out, stop


def _schema(buf, p: int, end: int):
    from mcap.records import Schema
    sid = _U16.unpack_from(buf, p)[0]
    name, q = _string(buf, p + 2, end)
    encoding, q = _string(buf, q, end)
    n = _U32.unpack_from(buf, q)[0]
    if sid == 0 or q + 4 + n != end:
        raise _Bad("schema record lengths disagree")
    return Schema(id=sid, name=name, encoding=encoding, data=bytes(buf[q + 4:end]))


def _channel(buf, p: int, end: int):
    from mcap.records import Channel
    cid, sid = struct.unpack_from("<HH", buf, p)
    topic, q = _string(buf, p + 4, end)
    encoding, q = _string(buf, q, end)
    meta, q = _string_map(buf, q, end)
    if q != end:
        raise _Bad("channel record lengths disagree")
    return Channel(id=cid, schema_id=sid, topic=topic, message_encoding=encoding, metadata=meta)


def _metadata(buf, p: int, end: int):
    name, q = _string(buf, p, end)
    meta, q = _string_map(buf, q, end)
    if q != end:
        raise _Bad("metadata record lengths disagree")
    return name, meta


def _message_index(buf, p: int, end: int):
    cid = _U16.unpack_from(buf, p)[0]
    n = _U32.unpack_from(buf, p + 2)[0]
    if p + 6 + n != end or n % 16:
        raise _Bad("message index lengths disagree")
    return cid, np.frombuffer(buf, "<u8", n // 8, p + 6).reshape(-1, 2).copy()


def decompress(compression: bytes, data: bytes, usize: int) -> bytes:
    """A chunk's records from its compressed bytes: one whole frame and nothing after it.

    Bytes after the frame mean the extent read for the chunk is wrong (a damaged length
    field reaching into the next record); other readers refuse such a chunk, so it is refused
    here too. Raises on any fault."""
    if compression == b"zstd":
        import zstandard
        return zstandard.ZstdDecompressor().decompress(data, max_output_size=max(1, min(usize, 1 << 31)),
                                                       allow_extra_data=False)
    if compression == b"lz4":
        import lz4.frame
        dec = lz4.frame.LZ4FrameDecompressor()
        body = dec.decompress(data)
        if not dec.eof or dec.unused_data:
            raise ValueError("lz4 frame incomplete or followed by other bytes")
        return body
    return bytes(data)


def _chunk_records(body: bytes, sal: Salvage) -> list:
    """(channel id, log time, offset) of the messages of a chunk's records; schema and
    channel records inside the chunk are kept in ``sal``.  Raises _Bad."""
    msgs, p, n = [], 0, len(body)
    found = []
    while p < n:
        if p + 9 > n:
            raise _Bad("chunk records end mid-record")
        op, length = body[p], _U64.unpack_from(body, p + 1)[0]
        end = p + 9 + length
        if end > n:
            raise _Bad("chunk record overruns the chunk")
        if op == 0x05:
            if length < 22:
                raise _Bad("message record too short")
            cid, _, log_time = _MSG_FIELDS.unpack_from(body, p + 9)
            msgs.append((cid, log_time, p))
        elif op == 0x03:
            found.append(_schema(body, p + 9, end))
        elif op == 0x04:
            found.append(_channel(body, p + 9, end))
        else:
            raise _Bad(f"opcode 0x{op:02x} inside a chunk")
        p = end
    for rec in found:
        (sal.schemas if rec.__class__.__name__ == "Schema" else sal.channels).setdefault(rec.id, rec)
    return _message_rows(msgs)


def _message_rows(msgs: list) -> np.ndarray:
    return np.array(msgs, np.int64).reshape(-1, 3)


def _entries_of(msgs: np.ndarray, cid: int) -> np.ndarray:
    """(log time, offset) rows of channel ``cid``, sorted."""
    rows = msgs[msgs[:, 0] == cid][:, 1:]
    return rows[np.lexsort((rows[:, 1], rows[:, 0]))]


def _crc_field_hit(stored: int, computed: int) -> bool:
    """True when the CRCs differ in exactly one byte: the CRC field itself was damaged
    (a damaged record changes every byte of its CRC with odds of ~1e-7 against)."""
    diff = stored ^ computed
    return sum(1 for k in range(4) if (diff >> (8 * k)) & 0xFF) == 1


def _parse_chunk(buf, p: int, size: int, sal: Salvage, lenient: bool = False) -> tuple:
    """(end of the record, SoundChunk) for a sound chunk record at ``p``; raises _Bad.

    ``lenient``: the opcode, the record length or an inner length may be the damaged
    field: try each reading of the extent and compression and trust the CRC."""
    try:
        start, end_t, usize, crc, clen = _CHUNK_FIELDS.unpack_from(buf, p + 9)
        length = _U64.unpack_from(buf, p + 1)[0]
    except struct.error:
        raise _Bad("chunk header truncated") from None
    extent, why = None, "chunk does not parse"
    for cl in ([clen] if not lenient else sorted({clen, 0, 3, 4})):
        if cl > 4:
            why = "bad compression name"
            continue
        comp = bytes(buf[p + 41:p + 41 + cl])
        q = p + 41 + cl
        try:
            rlen = _U64.unpack_from(buf, q)[0]
        except struct.error:
            raise _Bad("chunk header truncated") from None
        ends = [q + 8 + rlen] + ([p + 9 + length] if lenient else [])
        for rec_end in dict.fromkeys(ends):
            if rec_end > size or rec_end < q + 8:
                why = "chunk overruns the file"
                continue
            consistent = (buf[p] == 0x06 and length == rec_end - p - 9 and cl == clen
                          and rec_end == q + 8 + rlen)
            if not lenient and not consistent:
                raise _Bad("chunk lengths disagree")
            if consistent:
                extent = rec_end
            data = bytes(buf[q + 8:rec_end])
            for name in ([comp] if comp in _COMPRESSIONS else (list(_COMPRESSIONS) if lenient else [])):
                try:
                    body = decompress(name, data, usize)
                except Exception:
                    why = "chunk does not decompress"
                    continue
                computed = zlib.crc32(body)
                mended = "" if consistent and name == comp else "chunk header damaged"
                if crc and computed != crc:
                    if not _crc_field_hit(crc, computed):
                        why = "chunk fails its CRC"
                        continue
                    mended = "chunk CRC field damaged"
                if not crc and len(body) != usize:
                    why = "chunk decompresses to the wrong size"
                    continue
                try:
                    msgs = _chunk_records(body, sal)
                except (_Bad, struct.error) as exc:
                    why = f"chunk records do not parse ({exc})"
                    continue
                if len(body) != usize:
                    mended = "chunk header damaged"
                return rec_end, SoundChunk(p, name.decode(), data, len(body), computed, msgs, rec_end, mended)
            if comp not in _COMPRESSIONS and not lenient:
                why = f"unknown chunk compression {comp!r}"
    raise _Bad(why, extent, (start, end_t))


def _strict_record(buf, q: int, size: int, sal: Salvage) -> bool:
    """Whether a whole, self-consistent record starts at ``q`` (resynchronisation)."""
    try:
        op, length = buf[q], _U64.unpack_from(buf, q + 1)[0]
        end = q + 9 + length
        if end > size:
            return False
        if op == 0x06:
            _parse_chunk(buf, q, size, Salvage())
        elif op == 0x03:
            _schema(buf, q + 9, end)
        elif op == 0x04:
            _channel(buf, q + 9, end)
        elif op == 0x07:
            _message_index(buf, q + 9, end)
        elif op == 0x0C:
            _metadata(buf, q + 9, end)
        else:
            return False
        return True
    except (_Bad, struct.error, IndexError):
        return False


def _resync(buf, start: int, size: int, sal: Salvage) -> int:
    for m in _CANDIDATE.finditer(buf, start, size):
        if _strict_record(buf, m.start(), size, sal):
            return m.start()
    return size


def _attach_index(sal: Salvage, last, cid: int, entries) -> None:
    """Message indexes after a dropped chunk say what it held (unless they are those of the
    kept chunk before it, whose own index region was damaged); those of a kept chunk must
    match its messages (else they are rebuilt)."""
    theirs = entries.astype(np.int64)
    theirs = theirs[np.lexsort((theirs[:, 1], theirs[:, 0]))]
    if isinstance(last, SoundChunk):
        if not np.array_equal(_entries_of(last.msgs, cid), theirs):
            sal.mended.append("message index damaged")
        return
    if not isinstance(last, DamagedRegion):
        return
    if sal.chunks and len(theirs) and np.array_equal(_entries_of(sal.chunks[-1].msgs, cid)[:, 0], theirs[:, 0]):
        return
    last.indexes.setdefault(cid, []).extend(theirs[:, 0].tolist())


def _data_end(buf, size: int) -> int:
    """Where the data section ends: the footer's summary start when the footer is sound and
    a DataEnd record ends there, else the end of the file."""
    foot = size - 8 - 29
    if foot < 8 or bytes(buf[size - 8:size]) != MCAP_MAGIC or buf[foot] != 0x02 or \
            _U64.unpack_from(buf, foot + 1)[0] != 20:
        return size
    start = _U64.unpack_from(buf, foot + 9)[0]
    if not 8 + 13 <= start <= foot or buf[start - 13] != 0x0F or _U64.unpack_from(buf, start - 12)[0] != 4:
        return size
    return start - 13


def _read_record(buf, p: int, size: int, sal: Salvage, last):
    """Read the record at ``p``: (next position, the chunk or damaged region that message
    indexes belong to), or None at the end of the data section.  Raises _Bad."""
    if p + 9 > size:
        raise _Bad("torn record header")
    op, length = buf[p], _U64.unpack_from(buf, p + 1)[0]
    end = p + 9 + length
    if op == 0x06:
        q, chunk = _parse_chunk(buf, p, size, sal)
        sal.chunks.append(chunk)
        return q, chunk
    if end > size:
        raise _Bad("record overruns the file")
    if op == 0x0F and length == 4:
        return None
    if op == 0x03:
        rec = _schema(buf, p + 9, end)
        sal.schemas.setdefault(rec.id, rec)
    elif op == 0x04:
        rec = _channel(buf, p + 9, end)
        sal.channels.setdefault(rec.id, rec)
    elif op == 0x07:
        _attach_index(sal, last, *_message_index(buf, p + 9, end))
    elif op == 0x0C:
        name, meta = _metadata(buf, p + 9, end)
        if name != "rosbag2":
            sal.metadata.append((name, meta))
    elif op in (0x01, 0x05, 0x09) and not (op == 0x01 and p != len(MCAP_MAGIC)):
        # weakly checked records (header, a message outside chunks, an attachment): a chunk
        # whose opcode was damaged into one of them must not be read as one
        try:
            q, chunk = _parse_chunk(buf, p, size, sal, lenient=True)
            sal.chunks.append(chunk)
            return q, chunk
        except (_Bad, struct.error):
            pass
        if op == 0x05:
            if length < 22 or sal.chunks:  # chunked writers put every message in a chunk
                raise _Bad("message record outside the chunks")
            cid, seq, log_time, pub = struct.unpack_from("<HIQQ", buf, p + 9)
            sal.loose.append((cid, log_time, pub, seq, bytes(buf[p + 31:end])))
    else:
        raise _Bad(f"unexpected opcode 0x{op:02x} in the data section")
    return end, last


def scan_file(path: Path) -> Salvage:
    """Every sound record of an MCAP file and every region that is not (see module docstring)."""
    sal = Salvage()
    size = path.stat().st_size
    with open(path, "rb") as fh:
        buf = mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ) if size else b""
    try:
        data_end = _data_end(buf, size) if size else 0
        p, last = len(MCAP_MAGIC), None
        while p < data_end:
            try:
                step = _read_record(buf, p, data_end, sal, last)
                if step is None:
                    break
                p, last = step
            except (_Bad, struct.error) as exc:
                try:
                    p, last = _parse_chunk(buf, p, data_end, sal, lenient=True)
                    sal.chunks.append(last)
                    continue
                except (_Bad, struct.error):
                    pass
                extent = getattr(exc, "extent", None)
                q = extent if extent else _resync(buf, p + 1, data_end, sal)
                last = DamagedRegion(p, q, str(exc), getattr(exc, "times", None))
                sal.lost.append(last)
                p = q
    finally:
        if size:
            buf.close()
    _index_only_regions(sal)
    sal.mended += [c.mended for c in sal.chunks if c.mended]
    return sal


def _index_size(chunk: SoundChunk) -> int:
    _, counts = np.unique(chunk.msgs[:, 0], return_counts=True)
    return int(np.sum(15 + 16 * counts))


def _index_only_regions(sal: Salvage) -> None:
    """A damaged region that spans exactly the message indexes of the kept chunk before it
    lost nothing (the indexes are rebuilt): it is mended, not lost."""
    ends = {c.end: c for c in sal.chunks}
    starts = sorted(c.offset for c in sal.chunks)
    for lost in list(sal.lost):
        prev = ends.get(lost.offset)
        if prev is None or lost.indexes:
            continue
        k = np.searchsorted(starts, lost.offset)
        nxt = starts[k] if k < len(starts) else None
        if nxt is not None and nxt - prev.end == _index_size(prev):
            sal.lost.remove(lost)
            sal.mended.append("message index damaged")


def strip_channels(chunk: SoundChunk, keep: set) -> tuple:
    """A chunk's records without the messages of channels not in ``keep``: (body, msgs)."""
    body = decompress(chunk.compression.encode(), chunk.data, chunk.usize)
    parts, msgs, pos, p = [], [], 0, 0
    while p < len(body):
        end = p + 9 + _U64.unpack_from(body, p + 1)[0]
        if body[p] != 0x05 or _U16.unpack_from(body, p + 9)[0] in keep:
            if body[p] == 0x05:
                msgs.append((_U16.unpack_from(body, p + 9)[0], _MSG_FIELDS.unpack_from(body, p + 9)[2], pos))
            parts.append(body[p:end])
            pos += end - p
        p = end
    return b"".join(parts), _message_rows(msgs)
