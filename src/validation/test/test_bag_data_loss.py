"""Nothing recorded is lost: every bag reads whole (claimed = rosbags = mcap), or is refused, or is marked.

Real bags (the recorder over DDS in its own process, reprocess, the writer), damaged
deterministically and with hypothesis (flipped bytes, truncations), interrupted with
SIGINT and SIGKILL; counted by metadata.yaml, rosbags and mcap.
"""
import os
import random
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest
import rclpy
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from rclpy.executors import SingleThreadedExecutor
from sensor_msgs.msg import Imu

from marcha_common.qos import IMU_QOS
from validation.bag_repair import repair_bag
from marcha_common.cdr import header_stamp_ns
from validation.bag_metadata import BagError
from validation.bag_reader import BagReader

sys.path.insert(0, str(Path(__file__).parent))
from test_bag_io import write_bag  # noqa: E402

TOPIC = "/dl_pelvis/imu/data_raw"


def counts(bag: Path) -> tuple:
    """(claimed by metadata.yaml, read by rosbags, read by mcap, by BagReader)."""
    from mcap.reader import make_reader
    from rosbags.rosbag2 import Reader
    info = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    with Reader(bag) as r:
        n_rosbags = sum(1 for _ in r.messages())
    n_mcap = 0
    for rel in info["relative_file_paths"]:
        with open(bag / rel, "rb") as fh:
            n_mcap += sum(1 for _ in make_reader(fh, validate_crcs=True).iter_messages())
    return info["message_count"], n_rosbags, n_mcap, BagReader(bag).message_count


def assert_reads_whole(bag: Path) -> int:
    c = counts(bag)
    assert len(set(c)) == 1, f"claimed, rosbags, mcap, BagReader: {c}"
    return c[0]


def contents(bag: Path) -> list:
    return sorted((m.topic, m.log_time_ns, m.data) for m in BagReader(bag).messages(ordered=False))


def cli(module, *args, timeout=60):
    return subprocess.run([sys.executable, "-m", f"validation.{module}", *map(str, args)], capture_output=True,
                          text=True, timeout=timeout, env=os.environ)


def assert_one_line(out, code, *fragments):
    lines = out.stderr.strip().splitlines()
    assert out.returncode == code and len(lines) == 1 and "Traceback" not in out.stderr, \
        (out.returncode, out.stderr)
    for f in fragments:
        assert str(f) in lines[0], (f, lines[0])


# --- a recorder in its own process, over DDS ------------------------------------------------------

class LiveRecording:
    """``validation record`` in a subprocess, fed one IMU stream by this process."""

    def __init__(self, ctx, bag: Path):
        self.bag = bag
        self.proc = subprocess.Popen([sys.executable, "-m", "validation.record", "--ros-args",
                                      "-p", f"output:={bag}", "-p", "flush_period_s:=0.25",
                                      "-p", "discovery_period_s:=0.1", "-p", f"topic_regex:=^{TOPIC}$"],
                                     env=os.environ, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        self.node = rclpy.create_node("dl_pelvis", context=ctx)
        self.pub = self.node.create_publisher(Imu, TOPIC, IMU_QOS)
        self.ex = SingleThreadedExecutor(context=ctx)
        self.ex.add_node(self.node)
        self.sent = 0
        end = time.monotonic() + 30
        while self.pub.get_subscription_count() == 0 and time.monotonic() < end:
            self.ex.spin_once(timeout_sec=0.05)
        assert self.pub.get_subscription_count() > 0, "the recorder never subscribed"
        time.sleep(0.3)

    def publish_for(self, seconds: float) -> None:
        m = Imu()
        m.header.frame_id = "dl_pelvis_imu"
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            m.header.stamp.sec, m.header.stamp.nanosec = divmod(5_000_000_000 + self.sent * 5_000_000, 10**9)
            self.pub.publish(m)
            self.sent += 1
            time.sleep(0.005)

    def stop(self, sig) -> None:
        self.proc.send_signal(sig)
        self.proc.wait(timeout=20)
        self.ex.shutdown()
        self.node.destroy_node()

    def kill_if_alive(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()


def _bag_files(bag: Path) -> list:
    """The bag folder's files, without the recorder's own atomic metadata write in flight
    (``metadata.yaml.tmp`` exists for an instant each time it rewrites the live metadata)."""
    return sorted(p.name for p in bag.iterdir() if p.name != "metadata.yaml.tmp")


def gap_free_prefix(bag: Path) -> int:
    stamps = sorted((header_stamp_ns(m.data) - 5_000_000_000) // 5_000_000
                    for m in BagReader(bag).messages([TOPIC], ordered=False))
    assert stamps == list(range(len(stamps))), "the recorded messages are not a gap-free prefix"
    return len(stamps)


def test_a_bag_being_recorded_is_refused_by_repair_play_and_readers(ctx, tmp_path):
    bag = tmp_path / "live"
    rec = LiveRecording(ctx, bag)
    try:
        rec.publish_for(1.5)
        files = _bag_files(bag)
        out = cli("repair", bag)
        assert_one_line(out, 2, bag, "being written by validation record", f"pid {rec.proc.pid}", "stop it")
        assert _bag_files(bag) == files  # nothing swapped, no .orig
        with pytest.raises(BagError, match="being written by validation record"):
            BagReader(bag)
        assert_one_line(cli("play", bag), 2, "being written")
        from validation.compare import CompareError, read_bag_angles
        with pytest.raises(CompareError, match="being written"):
            read_bag_angles(bag)
        rec.publish_for(0.5)
        rec.stop(signal.SIGINT)
    finally:
        rec.kill_if_alive()
    assert rec.proc.returncode == 0, rec.proc.stderr.read()
    assert not (bag / ".marcha-writer.lock").exists()
    n = assert_reads_whole(bag)
    assert gap_free_prefix(bag) == n - 1  # + /session_info
    assert n - 1 >= 0.9 * rec.sent, (n, rec.sent)
    assert_one_flip_costs_one_chunk(bag, tmp_path / "flipped")


def chunk_count(f: Path, ci) -> int:
    from validation.bag_reader import chunk_message_records
    with open(f, "rb") as fh:
        return sum(1 for _ in chunk_message_records(BagReader._read_chunk(fh, f, ci)))


def assert_one_flip_costs_one_chunk(bag: Path, dst: Path) -> None:
    """A byte flipped in the data of a middle chunk of a real bag: exactly that chunk's
    messages are dropped and reported, the rest reads whole."""
    from mcap.reader import make_reader
    f = sorted(bag.glob("*.mcap"))[0]
    with open(f, "rb") as fh:
        chunks = sorted(make_reader(fh).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)
    ci = chunks[len(chunks) // 2]
    lost = chunk_count(f, ci)
    total = BagReader(bag).message_count
    shutil.copytree(bag, dst)
    data = bytearray((dst / f.name).read_bytes())
    data[ci.chunk_start_offset + ci.chunk_length - 10] ^= 0x10  # in the compressed records
    (dst / f.name).write_bytes(data)
    reports = repair_bag(dst)
    assert sum(d.count for r in reports for d in r.dropped) == lost
    assert assert_reads_whole(dst) == total - lost


def test_sigkill_at_a_random_time_then_repair_reads_whole(ctx, tmp_path):
    rnd = random.Random(7)
    for k in range(2):
        bag = tmp_path / f"killed{k}"
        rec = LiveRecording(ctx, bag)
        try:
            rec.publish_for(rnd.uniform(0.3, 1.5))
            rec.stop(signal.SIGKILL)
        finally:
            rec.kill_if_alive()
        with pytest.raises(BagError, match="repair"):
            BagReader(bag)  # not closed: refused until repaired
        out = cli("repair", bag)
        assert out.returncode == 0 and "repaired" in out.stdout, out.stderr
        info = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
        assert info["custom_data"]["marcha_bag_state"] == "repaired"
        n = assert_reads_whole(bag)
        kept = gap_free_prefix(bag)
        assert kept == n - 1 and rec.sent - 120 <= kept <= rec.sent, (kept, rec.sent)  # ≤ 0.6 s of tail


# --- flipped bytes ----------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def written(tmp_path_factory):
    """A closed bag of 70 chunks, its messages and its chunk index."""
    from mcap.reader import make_reader
    bag = tmp_path_factory.mktemp("flip") / "b"
    w, sent = write_bag(bag, n=3000, compression="zstd", chunk_size=20_000)
    w.close()
    with open(bag / "b_0.mcap", "rb") as fh:
        summary = make_reader(fh).get_summary()
    return bag, sorted(sent), sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset), summary


def damaged_copy(src: Path, dst: Path, edit) -> Path:
    shutil.copytree(src, dst)
    f = dst / "b_0.mcap"
    data = bytearray(f.read_bytes())
    f.write_bytes(edit(data))
    return dst


def chunk_messages(sent, ci) -> list:
    """The messages of one chunk (the writer fills chunks in log-time order: a time range)."""
    return [s for s in sent if ci.message_start_time <= s[1] <= ci.message_end_time]


@pytest.mark.parametrize("field, offset", [("records", 300), ("opcode", 0), ("record length", 3),
                                           ("uncompressed size", 25), ("crc", 34), ("compression length", 41),
                                           ("records length", 51), ("message index", None)])
def test_one_flipped_byte_keeps_every_intact_chunk(written, tmp_path, field, offset):
    bag, sent, chunks, _ = written
    ci = chunks[20]
    where = ci.chunk_start_offset + (offset if offset is not None else ci.chunk_length + 20)

    def flip(d):
        d[where] ^= 0x5A
        return d
    damaged = damaged_copy(bag, tmp_path / "d", flip)
    try:  # the damage is found, or it is in a field the readers do not need: never wrong data
        assert contents(damaged) == sent and field != "records"
    except BagError:
        pass
    out = cli("repair", damaged)
    assert out.returncode == 0, out.stderr
    got = contents(damaged)
    assert assert_reads_whole(damaged) == len(got)
    lost = chunk_messages(sent, ci)
    if field == "records":  # the chunk's content is gone; its message indexes say what it held
        assert got == sorted(set(sent) - set(lost))
        topics = {}
        for t, lt, _ in lost:
            topics.setdefault(t, []).append(lt)
        for t, lts in topics.items():
            line = [x for x in out.stdout.splitlines() if "dropped" in x and t in x]
            assert line and f"{len(lts)} messages" in line[0], out.stdout
    else:  # a header or index field: the data is intact, the chunk is kept
        assert got == sent, field
        assert "dropped" not in out.stdout.replace("0 bytes dropped", "")
    assert (damaged / "b_0.mcap.orig").is_file()


@pytest.mark.parametrize("opcode", [0x00, 0x01, 0x02, 0x03, 0x05, 0x07, 0x08, 0x09, 0x0C, 0x0F, 0x10, 0xFF])
@pytest.mark.parametrize("record", ["chunk", "message index"])
def test_a_damaged_opcode_loses_nothing(written, tmp_path, opcode, record):
    """A chunk's (or its first message index's) opcode turned into any other: the CRC shows
    the data is intact, nothing is dropped and nothing after it is skipped."""
    bag, sent, chunks, _ = written
    ci = chunks[30]
    where = ci.chunk_start_offset + (0 if record == "chunk" else ci.chunk_length)

    def damage(d):
        d[where] = opcode
        return d
    damaged = damaged_copy(bag, tmp_path / "op", damage)
    reports = repair_bag(damaged)
    assert contents(damaged) == sent and not reports[0].dropped, reports[0]
    assert_reads_whole(damaged)


@pytest.mark.parametrize("grow", [8, 16, 64])
def test_a_chunk_records_length_reaching_into_the_next_record_is_not_kept_as_read(written, tmp_path, grow):
    """A records length a few bytes too long still decompresses (the frame ends where it
    ends); the bytes after it belong to the next record, and a chunk rewritten with them is
    one other readers refuse. The repair takes the record's own length instead."""
    bag, sent, chunks, _ = written
    ci = chunks[20]
    at = ci.chunk_start_offset + 45   # the records length, after the "zstd" compression name

    def lengthen(d):
        d[at:at + 8] = (int.from_bytes(d[at:at + 8], "little") + grow).to_bytes(8, "little")
        return d
    damaged = damaged_copy(bag, tmp_path / "d", lengthen)
    repair_bag(damaged)
    assert contents(damaged) == sent
    assert_reads_whole(damaged)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_random_flips_in_chunks_and_truncations(written, tmp_path, data):
    bag, sent, chunks, _ = written
    dst = Path(tempfile.mkdtemp(dir=tmp_path)) / "b"
    truncate = data.draw(st.booleans())
    size = (bag / "b_0.mcap").stat().st_size
    if truncate:
        cut = data.draw(st.integers(9, size - 1))
        damaged = damaged_copy(bag, dst, lambda d: d[:cut])
        hit = [c for c in chunks if c.chunk_start_offset + c.chunk_length > cut]
    else:
        if data.draw(st.booleans()):  # in a chunk or its message indexes
            ci = data.draw(st.sampled_from(chunks))
            where = data.draw(st.integers(ci.chunk_start_offset,
                                          ci.chunk_start_offset + ci.chunk_length + ci.message_index_length - 1))
        else:  # anywhere from the first chunk on: chunks, indexes, metadata, summary, footer
            where = data.draw(st.integers(chunks[0].chunk_start_offset, size - 1))
        xor = data.draw(st.integers(1, 255))
        ci = next((c for c in chunks if c.chunk_start_offset <= where <
                   c.chunk_start_offset + c.chunk_length + c.message_index_length), None)

        def flip(d):
            d[where] ^= xor
            return d
        damaged = damaged_copy(bag, dst, flip)
        hit = [ci] if ci is not None else []
    try:
        repair_bag(damaged)
    except BagError as exc:  # refused in one line: only when nothing is left to keep
        assert "\n" not in str(exc) and truncate
        return
    got = contents(damaged)
    assert assert_reads_whole(damaged) == len(got)
    assert set(got) <= set(sent), "repair invented messages"
    must_keep = set(sent) - {m for c in hit for m in chunk_messages(sent, c)}
    if truncate:  # a torn file keeps the records before the cut (the first chunk after the channels)
        must_keep = {m for m in must_keep if m[1] <= max((c.message_end_time for c in chunks
                                                          if c.chunk_start_offset + c.chunk_length <= cut),
                                                         default=-1)}
    assert must_keep <= set(got), f"{len(must_keep - set(got))} intact messages dropped"


def test_a_second_repair_keeps_the_first_backup(written, tmp_path):
    bag, sent, chunks, _ = written

    def flip(d):
        d[chunks[3].chunk_start_offset + 200] ^= 1
        return d
    damaged = damaged_copy(bag, tmp_path / "twice", flip)
    first = repair_bag(damaged)[0]
    again = damaged / "b_0.mcap"
    d = bytearray(again.read_bytes())
    again.write_bytes(bytes(d[:len(d) // 2]))
    second = repair_bag(damaged)[0]
    assert first.backup != second.backup and Path(first.backup).is_file() and Path(second.backup).is_file()
    assert Path(first.backup).read_bytes() != Path(second.backup).read_bytes()
    assert_reads_whole(damaged)


REPAIR_ON_FULL_DISK = r"""
import resource, signal, sys
from validation.bag_metadata import BagError
from validation.bag_repair import repair_bag
signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # over the limit write() fails with EFBIG like ENOSPC
resource.setrlimit(resource.RLIMIT_FSIZE, (int(sys.argv[2]), int(sys.argv[2])))
try:
    repair_bag(sys.argv[1])
except BagError as exc:
    print("ERR", exc)
"""


def test_repair_on_a_full_disk_leaves_the_bag_as_it_was(written, tmp_path):
    bag, sent, chunks, _ = written
    damaged = damaged_copy(bag, tmp_path / "full", lambda d: d[:len(d) * 2 // 3])
    before = {p.name: p.read_bytes() for p in damaged.iterdir()}
    out = subprocess.run([sys.executable, "-c", REPAIR_ON_FULL_DISK, str(damaged), "50000"], capture_output=True,
                         text=True, timeout=60)
    assert out.stdout.startswith("ERR") and "repair failed" in out.stdout, out.stdout + out.stderr
    assert {p.name: p.read_bytes() for p in damaged.iterdir()} == before  # no .repairing, no .tmp, no change


# --- metadata.yaml ------------------------------------------------------------------------------

@pytest.mark.parametrize("text, problem", [("rosbag2_bagfile_information: [a\n  b: : :\n", "YAML error at line"),
                                           (b"\xff\xfe\x00binary", "not UTF-8"),
                                           ("just text", "no rosbag2_bagfile_information"),
                                           ("rosbag2_bagfile_information:\n  version: 99\n", "version 99")])
def test_bad_metadata_is_one_line(written, tmp_path, text, problem):
    bag = damaged_copy(written[0], tmp_path / "m", lambda d: d)
    meta = bag / "metadata.yaml"
    meta.write_bytes(text if isinstance(text, bytes) else text.encode())
    with pytest.raises(BagError) as err:
        BagReader(bag)
    assert problem in str(err.value) and "\n" not in str(err.value) and "metadata.yaml" in str(err.value)
    assert_one_line(cli("play", bag), 2, problem)


def test_a_claim_the_files_do_not_hold_is_refused_then_repaired(written, tmp_path):
    bag = damaged_copy(written[0], tmp_path / "c", lambda d: d)
    meta = bag / "metadata.yaml"
    info = yaml.safe_load(meta.read_text())
    info["rosbag2_bagfile_information"]["message_count"] += 5
    meta.write_text(yaml.safe_dump(info))
    with pytest.raises(BagError, match="claims 6006 messages but the MCAP files hold 6001"):
        BagReader(bag)
    repair_bag(bag)
    assert assert_reads_whole(bag) == 6001


# --- reprocess interrupted --------------------------------------------------------------------------

@pytest.fixture(scope="module")
def raw_session(simulated_raw_bag):
    return simulated_raw_bag("raw", seed=3, walk_s=30.0)[1]


def reprocess_until(raw: Path, out_bag: Path, stage: str, sig):
    """Start reprocess and send ``sig`` once its progress shows ``stage`` (or at the end)."""
    proc = subprocess.Popen([sys.executable, "-m", "validation.reprocess", str(raw), str(out_bag),
                             "--progress", "always", "--jobs", "1", "--csv", str(out_bag) + ".csv"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=os.environ)
    seen = b""
    while proc.poll() is None and stage.encode() not in seen:
        c = proc.stderr.read(1)
        if not c:
            break
        seen += c
    proc.send_signal(sig)
    _, rest = proc.communicate(timeout=60)
    return proc.returncode, (seen + rest).decode()


@pytest.mark.parametrize("stage", ["reading", "orientation", "joint angles", "writing"])
def test_ctrl_c_during_reprocess_leaves_nothing_ambiguous(raw_session, tmp_path, stage):
    out_bag = tmp_path / "out"
    code, err = reprocess_until(raw_session, out_bag, stage, signal.SIGINT)
    assert "Traceback" not in err, err
    if code == 0:  # finished before the signal: then whole
        assert_reads_whole(out_bag)
        return
    assert code == 130 and "interrupted; nothing written" in err, (code, err)
    assert not out_bag.exists() and not Path(str(out_bag) + ".csv").exists()


def test_sigkill_during_reprocess_is_refused_not_repaired(raw_session, tmp_path):
    outcomes = set()
    for k, stage in enumerate(["writing", "writing", "joint angles"]):
        out_bag = tmp_path / f"out{k}"
        reprocess_until(raw_session, out_bag, stage, signal.SIGKILL)
        if not out_bag.exists():
            outcomes.add("absent")
            continue
        try:
            BagReader(out_bag)
        except BagError as exc:
            assert "incomplete: validation reprocess stopped before finishing it" in str(exc)
            assert_one_line(cli("repair", out_bag), 2, "incomplete", "not repaired")
            outcomes.add("refused")
            continue
        assert_reads_whole(out_bag)
        outcomes.add("whole")
    assert outcomes & {"refused", "whole"}, outcomes


def test_a_flip_in_a_reprocessed_bag_costs_one_chunk(raw_session, tmp_path):
    """reprocess's output (copied raw chunks, then its own chunks overlapping them in time)."""
    out = cli("reprocess", raw_session, tmp_path / "o", timeout=120)
    assert out.returncode == 0, out.stderr
    assert_reads_whole(tmp_path / "o")
    assert_one_flip_costs_one_chunk(tmp_path / "o", tmp_path / "flipped")


def test_failed_csv_leaves_no_output_bag(raw_session, tmp_path):
    # A CSV that cannot be written is refused before any work...
    out = cli("reprocess", raw_session, tmp_path / "o", "--csv", tmp_path / "no_dir" / "a.csv", timeout=120)
    assert_one_line(out, 2, "a.csv", "--csv")
    assert not (tmp_path / "o").exists()
    # ...and one that fails at the end (here: a folder took its name) removes the bag written before it.
    from validation.pipeline import run_pipeline
    from validation.pipeline_config import PipelineError
    taken = tmp_path / "taken.csv"
    taken.mkdir()
    with pytest.raises(PipelineError, match="cannot write CSV"):
        run_pipeline(str(raw_session), str(tmp_path / "o2"), csv_path=str(taken))
    assert not (tmp_path / "o2").exists() and not list(tmp_path.glob("taken.csv.partial*"))


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGKILL])
def test_repair_interrupted_at_random_times_loses_nothing(written, tmp_path, sig):
    bag, sent, chunks, _ = written
    rnd = random.Random(int(sig))
    for k in range(4):
        damaged = damaged_copy(bag, tmp_path / f"i{k}", lambda d: d[:len(d) * 3 // 4])
        proc = subprocess.Popen([sys.executable, "-m", "validation.repair", str(damaged)], env=os.environ,
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        time.sleep(rnd.uniform(0.2, 1.5))
        proc.send_signal(sig)
        _, err = proc.communicate(timeout=30)
        assert "Traceback" not in err, err
        assert (damaged / "b_0.mcap").is_file() and not list(damaged.glob("*.repairing"))
        try:
            BagReader(damaged)  # repaired whole, or still refused: never in between
        except BagError as exc:
            assert "repair" in str(exc), str(exc)
        repair_bag(damaged)
        got = contents(damaged)
        assert assert_reads_whole(damaged) == len(got) and set(got) <= set(sent)
        cut = (bag / "b_0.mcap").stat().st_size * 3 // 4
        last = max(c.message_end_time for c in chunks if c.chunk_start_offset + c.chunk_length <= cut)
        assert {m for m in sent if m[1] <= last} <= set(got)


def test_a_full_disk_leaves_no_temporary_file(tmp_path):
    from test_bag_io import DISK_FULL_SCRIPT
    bag = tmp_path / "full"
    out = subprocess.run([sys.executable, "-c", DISK_FULL_SCRIPT, str(bag)], capture_output=True, text=True,
                         timeout=60)
    assert "ERR" in out.stdout, out.stderr
    assert sorted(p.name for p in bag.iterdir()) == ["full_0.mcap", "metadata.yaml"]  # lock released, no .tmp
    with pytest.raises(BagError, match="not closed"):
        BagReader(bag)
    repair_bag(bag)
    assert_reads_whole(bag)
