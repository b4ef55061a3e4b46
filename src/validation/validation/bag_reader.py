"""Reading a rosbag2 bag with MCAP storage (a directory with metadata.yaml, a directory
of .mcap files, or one .mcap file).

Two paths: :meth:`BagReader.messages` yields one message at a time (the ``mcap``
library's reader in log-time order; in file order the chunks are parsed directly), and
:meth:`BagReader.read_topics` reads whole topics at once for the offline tools (each
chunk decompressed and CRC-checked once, its messages located through the chunk's
message indexes and copied out with numpy).  Every problem raises
:class:`validation.bag_metadata.BagError` naming the file.  No rclpy import.
"""
from __future__ import annotations

import json
import struct
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml

from validation import bag_state
from validation.bag_metadata import (MCAP_MAGIC, SESSION_METADATA_NAME, STORAGE_ID, BagError, TopicInfo,
                                     read_metadata)
from validation.bag_payloads import PayloadBlock, rows_view
from validation.mcap_scan import decompress

# --- reader ------------------------------------------------------------------------------------

def chunk_message_records(body: bytes):
    """(channel id, log time, data bytes) of each message record of a decompressed chunk."""
    unpack_len = struct.Struct("<Q").unpack_from
    unpack_msg = struct.Struct("<HIQQ").unpack_from
    mv = memoryview(body)
    p, end = 0, len(body)
    while p < end:
        ln = unpack_len(body, p + 1)[0]
        if body[p] == 0x05:
            cid, _, log_time, _ = unpack_msg(body, p + 9)
            yield cid, log_time, bytes(mv[p + 31:p + 9 + ln])
        p += 9 + ln


@dataclass
class BagMessage:
    topic: str
    type: str
    log_time_ns: int
    data: bytes


@dataclass
class TopicMessages:
    """All messages of one topic (:meth:`BagReader.read_topics`): ``log_ns`` (n,) int64
    receive times in file order, ``payloads`` the CDR bytes (:class:`PayloadBlock`)."""
    topic: str
    type: str
    log_ns: np.ndarray
    payloads: "PayloadBlock"
    verbatim: np.ndarray | None = None   # (n,) bool: in a chunk of VerbatimChunks (copied whole)
    decoded: list | None = None          # read_topics(decode=...): one result per chunk, in order

    def __len__(self):
        return len(self.log_ns)


@dataclass
class VerbatimChunks:
    """Chunks of a bag that hold only messages of some topics, to be copied byte for byte
    (:meth:`BagWriter.copy_chunks`) instead of being decoded and compressed again.

    ``channel_ids``: topic -> the channel id its messages carry in these chunks (the copy
    must give the topic the same id); ``chunks``: (file, ChunkIndex) in file order.
    """
    channel_ids: dict = field(default_factory=dict)
    chunks: list = field(default_factory=list)


def has_footer(path: Path) -> bool:
    size = path.stat().st_size
    if size < 8 + 37:
        return False
    with open(path, "rb") as f:
        f.seek(-8, 2)
        return f.read(8) == MCAP_MAGIC


class BagReader:
    """Reads a rosbag2 MCAP bag (directory with metadata.yaml, a directory of .mcap files,
    or one .mcap file).  Every problem raises :class:`BagError` naming the file."""

    def __init__(self, path):
        self.path = Path(path)
        if not self.path.exists():
            raise BagError(self.path, "no such bag")
        self.metadata = None
        if self.path.is_dir():
            writer = bag_state.live_writer(self.path)
            if writer is not None:
                raise BagError(self.path, f"is being written by {bag_state.describe_writer(writer)}; "
                                          f"it can be read once that process has closed it")
            meta = self.path / "metadata.yaml"
            if meta.is_file():
                self.metadata = read_metadata(meta)
                storage = self.metadata.get("storage_identifier")
                rel = self.metadata.get("relative_file_paths") or []
                if storage != STORAGE_ID:
                    raise BagError(meta, f"storage {storage!r} is not supported (only mcap)")
                if not isinstance(rel, list) or not all(isinstance(r, str) for r in rel):
                    raise BagError(meta, "relative_file_paths is not a list of file names")
                problem = bag_state.unfinished_problem(self.path, bag_state.state_of(self.metadata))
                if problem:
                    raise BagError(self.path, problem)
                self.files = [self.path / r for r in rel]
            elif bag_state.stale_writer(self.path):  # its writer died before writing any metadata
                raise BagError(self.path, bag_state.unfinished_problem(self.path, bag_state.WRITING))
            else:
                self.files = sorted(self.path.glob("*.mcap"))
            if not self.files:
                raise BagError(self.path, "contains no MCAP file")
        else:
            writer = bag_state.live_writer(self.path.parent)
            if writer is not None:
                raise BagError(self.path, f"is being written by {bag_state.describe_writer(writer)}; "
                                          f"it can be read once that process has closed it")
            self.files = [self.path]
        for f in self.files:
            if not f.is_file():
                raise BagError(f, "listed in metadata.yaml but missing")
            with open(f, "rb") as fh:
                if fh.read(8) != MCAP_MAGIC:
                    raise BagError(f, "not an MCAP file (bad magic)")
            if not has_footer(f):
                raise BagError(f, "truncated (no MCAP footer: recorder killed or disk full?); "
                                  "run `ros2 run validation repair` on the bag")
        self.topics: dict = {}
        self.mcap_metadata: dict = {}
        self.threads = 1  # decompression threads of read_topics
        self._decode_fns, self._drop_verbatim = {}, False
        self.verbatim_chunks = VerbatimChunks()
        self._summaries = []
        for f in self.files:
            self._read_summary(f)
        claimed = (self.metadata or {}).get("message_count")
        if isinstance(claimed, int) and claimed != self.message_count:
            raise BagError(self.path / "metadata.yaml",
                           f"claims {claimed} messages but the MCAP files hold {self.message_count} "
                           f"(run `ros2 run validation repair` on the bag to rebuild it)")

    def _read_summary(self, f: Path) -> None:
        from mcap.reader import make_reader
        try:
            with open(f, "rb") as fh:
                reader = make_reader(fh)
                summary = reader.get_summary()
                if summary is None:
                    raise BagError(f, "MCAP file has no summary section")
                header = reader.get_header()
                if header.profile != "ros2":
                    raise BagError(f, f"MCAP profile {header.profile!r} is not ros2")
                meta = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        except BagError:
            raise
        except Exception as exc:
            raise BagError(f, f"corrupt MCAP ({type(exc).__name__}: {exc})") from None
        self._summaries.append(summary)
        for name, data in meta.items():
            if name != "rosbag2":
                self.mcap_metadata.setdefault(name, data)
        counts = summary.statistics.channel_message_counts if summary.statistics else {}
        for cid, ch in summary.channels.items():
            schema = summary.schemas.get(ch.schema_id)
            if ch.message_encoding != "cdr" or schema is None:
                continue
            qos = []
            if "offered_qos_profiles" in ch.metadata:
                try:
                    qos = yaml.safe_load(ch.metadata["offered_qos_profiles"]) or []
                except yaml.YAMLError:
                    qos = []
            t = self.topics.setdefault(ch.topic, TopicInfo(ch.topic, schema.name, qos, 0,
                                                           ch.metadata.get("topic_type_hash", "")))
            t.message_count += counts.get(cid, 0)

    @property
    def message_count(self) -> int:
        return sum(t.message_count for t in self.topics.values())

    @property
    def start_ns(self) -> int | None:
        s = [x.statistics.message_start_time for x in self._summaries if x.statistics and x.statistics.message_count]
        return min(s) if s else None

    @property
    def end_ns(self) -> int | None:
        s = [x.statistics.message_end_time for x in self._summaries if x.statistics and x.statistics.message_count]
        return max(s) if s else None

    def messages(self, topics=None, ordered: bool = True):
        """Yield :class:`BagMessage` in log-time order (files in order), optionally only ``topics``
        (the ``mcap`` library's reader and chunk parser; chunk CRCs checked).

        ``ordered=False``: in file order (as written: receive order for a recorded bag), one
        chunk in memory at a time.
        """
        from mcap.reader import make_reader
        wanted = None if topics is None else set(topics)
        for k, f in enumerate(self.files):
            try:
                if not ordered and self._summaries[k].chunk_indexes:
                    yield from self._chunks_in_file_order(f, self._summaries[k], wanted)
                    continue
                with open(f, "rb") as fh:
                    reader = make_reader(fh, validate_crcs=True)
                    for schema, channel, msg in reader.iter_messages(
                            topics=None if wanted is None else list(wanted), log_time_order=ordered):
                        if channel.message_encoding != "cdr" or schema is None:
                            continue
                        yield BagMessage(channel.topic, schema.name, msg.log_time, msg.data)
            except BagError:
                raise
            except Exception as exc:
                raise BagError(f, f"corrupt MCAP data ({type(exc).__name__}: {exc})") from None

    @staticmethod
    def _chunks_in_file_order(f: Path, summary, wanted):
        """Messages of a chunked file in file order, chunk by chunk (the library's reader in
        insertion order decompresses every chunk before it yields the first message)."""
        from mcap.data_stream import ReadDataStream
        from mcap.records import Chunk, Message
        from mcap.stream_reader import breakup_chunk
        topic_of = {}
        for cid, ch in summary.channels.items():
            schema = summary.schemas.get(ch.schema_id)
            if ch.message_encoding == "cdr" and schema is not None and (wanted is None or ch.topic in wanted):
                topic_of[cid] = (ch.topic, schema.name)
        if not topic_of:
            return
        with open(f, "rb") as fh:
            for ci in sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset):
                if wanted is not None and ci.message_index_offsets and \
                        not any(cid in topic_of for cid in ci.message_index_offsets):
                    continue  # no wanted channel in this chunk
                fh.seek(ci.chunk_start_offset + 1 + 8)
                for rec in breakup_chunk(Chunk.read(ReadDataStream(fh)), validate_crc=True):
                    t = topic_of.get(rec.channel_id) if isinstance(rec, Message) else None
                    if t is not None:
                        yield BagMessage(t[0], t[1], rec.log_time, rec.data)

    @staticmethod
    def _read_chunk(fh, f: Path, ci, with_index: bool = False, rec: bytes | None = None):
        """Decompressed records of the chunk ``ci`` (CRC checked), and with ``with_index`` the
        raw bytes of its message index records (starting at ``ci.chunk_start_offset + ci.chunk_length``).
        ``rec``: the chunk's bytes already read (then ``fh`` is not used)."""
        if rec is None:
            fh.seek(ci.chunk_start_offset)
            rec = fh.read(ci.chunk_length + (ci.message_index_length if with_index else 0))
        if len(rec) < ci.chunk_length or rec[0] != 0x06:
            raise BagError(f, f"chunk at offset {ci.chunk_start_offset} is unreadable")
        pos = 9 + 8 + 8
        usize = struct.unpack_from("<Q", rec, pos)[0]
        crc = int.from_bytes(rec[pos + 8:pos + 12], "little")
        pos += 12
        n = int.from_bytes(rec[pos:pos + 4], "little")
        comp = rec[pos + 4:pos + 4 + n].decode()
        pos += 4 + n
        rlen = struct.unpack_from("<Q", rec, pos)[0]
        body = rec[pos + 8:pos + 8 + rlen]
        if comp not in ("", "zstd", "lz4"):
            raise BagError(f, f"unsupported chunk compression {comp!r}")
        body = decompress(comp.encode(), body, usize)
        if len(body) != usize:
            raise BagError(f, f"chunk at offset {ci.chunk_start_offset} decompresses to {len(body)} bytes, "
                              f"not {usize}")
        if crc and zlib.crc32(body) != crc:
            raise BagError(f, f"chunk at offset {ci.chunk_start_offset} fails its CRC")
        return (body, rec[ci.chunk_length:]) if with_index else body

    def read_topics(self, topics=None, progress=None, verbatim=None, decode=None, drop_verbatim=False) -> dict:
        """Every message of ``topics`` (None: all) at once: topic -> :class:`TopicMessages`
        (file order, which is receive order for a recorded bag).

        The bulk path of the offline tools: each chunk is decompressed and CRC-checked once,
        its messages located through the chunk's message indexes and copied out with numpy
        (no Python object per message for fixed-size payloads).  A chunk without usable
        message indexes is parsed record by record.  ``progress(fraction)`` now and then.

        ``verbatim``: topics (among those read) whose pure chunks may be copied whole: the
        chunks holding nothing but messages of them are listed in ``self.verbatim_chunks``
        (:class:`VerbatimChunks`) and their messages flagged in ``TopicMessages.verbatim``.

        ``decode``: topic -> function of a :class:`PayloadBlock`, applied chunk by chunk (in
        the reading threads); the results, in order, are ``TopicMessages.decoded``.  With
        ``drop_verbatim`` the payloads of verbatim chunks are not kept (``payloads`` then holds
        only the messages whose ``verbatim`` flag is False): a copied raw stream then costs
        its decoded arrays only, not its bytes too.
        """
        self._decode_fns = dict(decode or {})
        self._drop_verbatim = bool(drop_verbatim)
        wanted = None if topics is None else set(topics)
        self.verbatim_chunks = VerbatimChunks()
        parts = {}   # topic -> list of (log_ns array, PayloadBlock, verbatim flag, decoded)
        types = {}
        progress_state = [0, sum(len(s.chunk_indexes) for s in self._summaries) or 1, progress]
        for k, f in enumerate(self.files):
            summary = self._summaries[k]
            topic_of = {}
            for cid, ch in summary.channels.items():
                schema = summary.schemas.get(ch.schema_id)
                if ch.message_encoding == "cdr" and schema is not None and (wanted is None or ch.topic in wanted):
                    topic_of[cid] = ch.topic
                    types[ch.topic] = schema.name
            if not topic_of:
                continue
            if not summary.chunk_indexes:
                for m in self.messages(list(set(topic_of.values())), ordered=False):
                    parts.setdefault(m.topic, []).append((np.array([m.log_time_ns], np.int64),
                                                          PayloadBlock([m.data]), False, None))
                continue
            self._read_file_chunks(f, summary, topic_of, set(verbatim or ()), parts, progress_state)
        out = {topic: self._topic_messages(topic, types[topic], items) for topic, items in parts.items()}
        if wanted is not None:
            for t in wanted:
                if t in self.topics and t not in out:
                    out[t] = TopicMessages(t, self.topics[t].type, np.zeros(0, np.int64), PayloadBlock([]))
        return out

    def _read_file_chunks(self, f: Path, summary, topic_of: dict, verbatim: set, parts: dict,
                          progress_state: list) -> None:
        """:meth:`read_topics` over the chunks of one file: read in order, decompressed and
        parsed by a thread pool (zstd, crc32 and numpy's copies release the GIL), merged into
        ``parts`` in file order."""
        from concurrent.futures import ThreadPoolExecutor
        vc = self.verbatim_chunks
        # a topic keeps one channel id in the copied chunks (split files may renumber)
        copy_cids = set()
        for cid, topic in topic_of.items():
            if topic in verbatim and vc.channel_ids.setdefault(topic, cid) == cid:
                copy_cids.add(cid)
        pending = []

        def merge(limit):
            while len(pending) > limit:
                fut, ci_, local = pending.pop(0)
                if fut.result():
                    vc.chunks.append((f, ci_))
                for topic, items in local.items():
                    parts.setdefault(topic, []).extend(items)
        try:
            with open(f, "rb") as fh, ThreadPoolExecutor(max_workers=self.threads) as pool:
                for ci in sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset):
                    progress_state[0] += 1
                    done, total, progress = progress_state
                    if progress is not None and done % 50 == 0:
                        progress(done / total)
                    if ci.message_index_offsets and not any(cid in topic_of for cid in ci.message_index_offsets):
                        continue
                    fh.seek(ci.chunk_start_offset)
                    rec = fh.read(ci.chunk_length + ci.message_index_length)
                    local = {}
                    pending.append((pool.submit(self._read_chunk_messages, None, f, ci, topic_of, local,
                                                copy_cids, rec), ci, local))
                    merge(2 * self.threads)
                merge(0)
        except BagError:
            raise
        except Exception as exc:
            raise BagError(f, f"corrupt MCAP data ({type(exc).__name__}: {exc})") from None

    def _topic_messages(self, topic: str, type_name: str, items: list) -> "TopicMessages":
        """One topic's :class:`TopicMessages` from its per-chunk parts (in file order)."""
        logs = np.concatenate([i[0] for i in items]) if items else np.zeros(0, np.int64)
        blocks = [i[1] for i in items if i[1] is not None]
        widths = {b.block.shape[1] for b in blocks if b.block is not None}
        if blocks and all(b.block is not None for b in blocks) and len(widths) == 1:
            pl = PayloadBlock(np.concatenate([b.block for b in blocks]))
        else:
            pl = PayloadBlock([d for b in blocks for d in b.payloads()])
        copied = np.concatenate([np.full(len(i[0]), i[2], bool) for i in items]) if items else None
        fn = self._decode_fns.get(topic)
        decoded = [i[3] if i[3] is not None else fn(i[1]) for i in items] if fn is not None else None
        return TopicMessages(topic, type_name, logs, pl, copied, decoded)

    def _read_chunk_messages(self, fh, f: Path, ci, topic_of: dict, parts: dict, copy_cids=frozenset(),
                             rec: bytes | None = None) -> bool:
        """Append the chunk's messages of ``topic_of`` channels to ``parts``; True when the
        chunk holds nothing but messages of ``copy_cids`` channels (it may be copied whole)."""
        body, index_raw = self._read_chunk(fh, f, ci, with_index=True, rec=rec)
        arr = np.frombuffer(body, np.uint8)
        located = {}
        ok = bool(ci.message_index_offsets)
        if ok:
            base = ci.chunk_start_offset + ci.chunk_length
            for cid, off in ci.message_index_offsets.items():
                if cid not in topic_of:
                    continue
                p = off - base
                if p < 0 or p + 15 > len(index_raw) or index_raw[p] != 0x07 or \
                        int.from_bytes(index_raw[p + 9:p + 11], "little") != cid:
                    ok = False
                    break
                nbytes = int.from_bytes(index_raw[p + 11:p + 15], "little")
                if nbytes % 16 or p + 15 + nbytes > len(index_raw):
                    ok = False
                    break
                pairs = np.frombuffer(index_raw, "<u8", nbytes // 8, p + 15).reshape(-1, 2)
                offs = np.sort(pairs[:, 1].astype(np.int64))
                if len(offs) and (offs[-1] + 31 > len(body) or offs[0] < 0):
                    ok = False
                    break
                located[cid] = offs
        if ok:
            win8 = rows_view(arr, 8) if len(arr) >= 8 else None
            for cid, offs in located.items():
                if not len(offs):
                    located[cid] = (offs, np.zeros(0, np.int64), np.zeros(0, np.int64))
                    continue
                if not (np.all(arr[offs] == 5) and
                        np.all(rows_view(arr, 2)[offs + 9].copy().view("<u2")[:, 0] == cid)):
                    ok = False
                    break
                rec_len = win8[offs + 1].copy().view("<u8")[:, 0].astype(np.int64)
                if np.any(rec_len < 22) or np.any(offs + 9 + rec_len > len(body)):
                    ok = False
                    break
                located[cid] = (offs, rec_len - 22, win8[offs + 15].copy().view("<u8")[:, 0].astype(np.int64))
        if not ok:
            # no (or inconsistent) message index: parse the records one by one
            found = {}
            for cid, log_time, data in chunk_message_records(body):
                if cid in topic_of:
                    found.setdefault(cid, ([], []))
                    found[cid][0].append(log_time)
                    found[cid][1].append(data)
            for cid, (lts, datas) in found.items():
                parts.setdefault(topic_of[cid], []).append((np.array(lts, np.int64), PayloadBlock(datas), False, None))
            return False
        pure = (bool(copy_cids) and set(ci.message_index_offsets) <= copy_cids
                and sum(int(len(v[0])) * 31 + int(v[1].sum()) for v in located.values() if len(v[0])) == len(body))
        for cid, (offs, lens, lts) in located.items():
            if not len(offs):
                continue
            if lens.min() == lens.max():
                length = int(lens[0])
                block = rows_view(arr, length)[offs + 31] if length else np.zeros((len(offs), 0), np.uint8)
                pl = PayloadBlock(block)
            else:
                pl = PayloadBlock([body[o + 31:o + 31 + n] for o, n in zip(offs.tolist(), lens.tolist())])
            topic = topic_of[cid]
            fn = self._decode_fns.get(topic)
            dec = fn(pl) if fn is not None else None
            if pure and self._drop_verbatim and fn is not None:
                pl = None   # copied whole: the bytes are not needed again
            parts.setdefault(topic, []).append((lts, pl, pure, dec))
        return pure

    def session_info(self) -> dict:
        """The session context (subject, session, rig) the recorder stored, or {}."""
        meta = self.mcap_metadata.get(SESSION_METADATA_NAME)
        if meta and "json" in meta:
            try:
                return json.loads(meta["json"])
            except ValueError:
                pass
        return {}
