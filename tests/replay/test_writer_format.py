"""The recorder packs its hot records itself (replay/writer.py): check them against the
libraries that define them, protobuf for frames and the `mcap` package for the file."""

from __future__ import annotations

import io
import struct
import zlib

import numpy as np
import pytest
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from mcap.opcode import Opcode
from mcap.reader import NonSeekingReader, SeekingReader
from mcap.records import (
    AttachmentIndex, Chunk, ChunkIndex, Footer, Message, MessageIndex, MetadataIndex,
    Statistics, SummaryOffset,
)
from mcap.stream_reader import StreamReader, breakup_chunk

from drivers.types import Frame
from replay import SessionRecorder
from replay import schema as S
from replay.writer import _varint, raw_image_parts
from replay_helpers import write_session


def _reference_varint(n: int) -> bytes:
    out = bytearray()
    while n >= 128:
        out.append((n & 127) | 128)
        n >>= 7
    out.append(n)
    return bytes(out)


def test_varint_is_protobufs():
    rng = np.random.default_rng(0)
    values = list(range(0, 20000)) + [2**k + d for k in range(64) for d in (-1, 0, 1)]
    values += [int(x) for x in rng.integers(0, 2**62, 5000)]
    for n in values:
        if n >= 0:
            assert _varint(n) == _reference_varint(n), n


TIMES = [0, 1, 127, 128, 999_999_999, 1_000_000_000, 1_000_000_001, 16_384_000_000_000,
         123_456_789_012, 2**40, 2**63 - 1]


@pytest.mark.parametrize("shape", [(128, 128), (10, 12), (1, 1), (0, 5), (5, 0), (480, 640), (3, 200)])
def test_raw_image_bytes_are_what_protobuf_serialises(shape):
    rng = np.random.default_rng(shape[0] * 1000 + shape[1])
    image = rng.integers(0, 256, size=shape, dtype=np.uint8)
    for time_ns in TIMES + [int(x) for x in rng.integers(0, 2**50, 20)]:
        parts, size = raw_image_parts(image, time_ns)
        data = b"".join(parts)
        assert len(data) == size
        expected = S.frame_to_raw_image(Frame(image=image, time_ns=time_ns, sequence=0))
        assert data == expected.SerializeToString(), (shape, time_ns)
        back = RawImage.FromString(data)
        assert back == expected


def test_raw_image_of_a_strided_view_is_its_pixels():
    image = np.arange(40 * 30, dtype=np.uint32).astype(np.uint8).reshape(40, 30)[::2, 1::3]
    assert not image.flags.c_contiguous
    parts, _ = raw_image_parts(image, 42)
    expected = S.frame_to_raw_image(Frame(image=image, time_ns=42, sequence=0))
    assert b"".join(parts) == expected.SerializeToString()
    assert raw_image_parts(image, -1) is None  # negative times: protobuf encodes them


def test_a_negative_frame_time_is_written_by_protobuf(tmp_path):
    image = np.full((4, 6), 7, np.uint8)
    path = tmp_path / "neg.mcap"
    with SessionRecorder(path, session_id="x") as rec:
        rec.write_frame(Frame(image=image, time_ns=-5, sequence=3), log_time_ns=0)
    with open(path, "rb") as f:
        ((_, channel, message),) = list(SeekingReader(f, validate_crcs=True).iter_messages())
    assert channel.topic == S.TOPIC_FRAME
    assert message.data == S.frame_to_raw_image(Frame(image, -5, 3)).SerializeToString()


def top_level_records(data: bytes) -> list[tuple[int, int, bytes]]:
    """(offset, opcode, body) of every record of a complete file, magic to magic."""
    assert data[:8] == data[-8:] == b"\x89MCAP0\r\n"
    out, pos = [], 8
    while pos < len(data) - 8:
        opcode, length = struct.unpack_from("<BQ", data, pos)
        out.append((pos, opcode, data[pos + 9 : pos + 9 + length]))
        pos += 9 + length
    assert pos == len(data) - 8
    return out


def parse(opcode: int, body: bytes):
    from mcap.data_stream import ReadDataStream

    cls = {Opcode.CHUNK: Chunk, Opcode.MESSAGE_INDEX: MessageIndex, Opcode.CHUNK_INDEX: ChunkIndex,
           Opcode.STATISTICS: Statistics, Opcode.SUMMARY_OFFSET: SummaryOffset,
           Opcode.FOOTER: Footer, Opcode.ATTACHMENT_INDEX: AttachmentIndex,
           Opcode.METADATA_INDEX: MetadataIndex}[opcode]
    return cls.read(ReadDataStream(io.BytesIO(body)))


@pytest.mark.parametrize("compression", ["none", "lz4", "zstd"])
@pytest.mark.parametrize("steps_per_chunk", [1, 3])
def test_the_file_is_fully_indexed_as_the_mcap_library_reads_it(tmp_path, compression, steps_per_chunk):
    s = write_session(tmp_path / "run.mcap", episodes=(4, 3), compression=compression,
                      steps_per_chunk=steps_per_chunk)
    data = s.path.read_bytes()
    records = top_level_records(data)
    by_offset = {offset: (opcode, body) for offset, opcode, body in records}

    # Every chunk: CRC right, followed by one message index per channel, which index each
    # of its messages exactly once, at its offset in the chunk and with its log time.
    chunks = []
    for k, (offset, opcode, body) in enumerate(records):
        if opcode != Opcode.CHUNK:
            continue
        chunk = parse(opcode, body)
        assert chunk.compression == ("" if compression == "none" else compression)
        inner = breakup_chunk(chunk, validate_crc=True)
        assert chunk.uncompressed_crc != 0
        raw = (chunk.data if compression == "none" else
               __import__("lz4.frame").frame.decompress(chunk.data) if compression == "lz4" else
               __import__("zstandard").decompress(chunk.data))
        assert len(raw) == chunk.uncompressed_size and zlib.crc32(raw) == chunk.uncompressed_crc
        messages = {}  # offset in chunk -> Message
        pos = 0
        while pos < len(raw):
            op, length = struct.unpack_from("<BQ", raw, pos)
            assert op == Opcode.MESSAGE  # schemas and channels are outside the chunks
            messages[pos] = Message.read(
                __import__("mcap.data_stream").data_stream.ReadDataStream(
                    io.BytesIO(raw[pos + 9 : pos + 9 + length])), length)
            pos += 9 + length
        assert [m for m in inner] == list(messages.values())
        assert chunk.message_start_time == min(m.log_time for m in messages.values())
        assert chunk.message_end_time == max(m.log_time for m in messages.values())
        indexes = {}
        j = k + 1
        while j < len(records) and records[j][1] == Opcode.MESSAGE_INDEX:
            index = parse(Opcode.MESSAGE_INDEX, records[j][2])
            assert index.channel_id not in indexes
            indexes[index.channel_id] = (records[j][0], index)
            j += 1
        indexed = []
        for channel_id, (_, index) in indexes.items():
            for log_time, at in index.records:
                m = messages[at]
                assert (m.channel_id, m.log_time) == (channel_id, log_time)
                indexed.append(at)
        assert sorted(indexed) == sorted(messages)
        index_end = records[j][0] if j < len(records) else len(data) - 8
        chunks.append((offset, 9 + len(body), chunk, messages, indexes, index_end))

    # The summary: chunk indexes point at the chunks and their message indexes.
    footer = parse(Opcode.FOOTER, records[-1][2])
    summary = data[footer.summary_start : records[-1][0]]
    assert footer.summary_crc == zlib.crc32(
        summary + struct.pack("<BQQQ", Opcode.FOOTER, 20, footer.summary_start,
                              footer.summary_offset_start))
    summary_records = [(o, op, b) for o, op, b in records if footer.summary_start <= o < records[-1][0]]
    chunk_indexes = [parse(op, b) for _, op, b in summary_records if op == Opcode.CHUNK_INDEX]
    assert len(chunk_indexes) == len(chunks)
    for ci, (offset, length, chunk, messages, indexes, index_end) in zip(chunk_indexes, chunks):
        assert (ci.chunk_start_offset, ci.chunk_length) == (offset, length)
        assert ci.message_index_offsets == {c: o for c, (o, _) in indexes.items()}
        assert ci.message_index_length == index_end - (offset + length)
        assert (ci.message_start_time, ci.message_end_time) == (chunk.message_start_time,
                                                                chunk.message_end_time)
        assert ci.compression == chunk.compression
        assert (ci.compressed_size, ci.uncompressed_size) == (len(chunk.data), chunk.uncompressed_size)

    # Summary offsets name each group; statistics count what is there.
    groups = [parse(op, b) for _, op, b in summary_records if op == Opcode.SUMMARY_OFFSET]
    assert [g.group_opcode for g in groups] == [
        Opcode.SCHEMA, Opcode.CHANNEL, Opcode.STATISTICS, Opcode.CHUNK_INDEX,
        Opcode.ATTACHMENT_INDEX, Opcode.METADATA_INDEX]
    for g in groups:
        inside = [op for o, op, _ in summary_records if g.group_start <= o < g.group_start + g.group_length]
        assert inside and set(inside) == {g.group_opcode}
    assert footer.summary_offset_start == min(
        o for o, op, _ in summary_records if op == Opcode.SUMMARY_OFFSET)
    (stats,) = [parse(op, b) for _, op, b in summary_records if op == Opcode.STATISTICS]
    all_messages = [m for c in chunks for m in c[3].values()]
    assert stats.message_count == len(all_messages) == len(s.records)
    assert stats.chunk_count == len(chunks)
    assert stats.schema_count == stats.channel_count == len(S.TOPICS)
    assert stats.metadata_count == sum(1 for _, op, _ in records if op == Opcode.METADATA) == 4
    assert stats.attachment_count == 1
    assert stats.message_start_time == min(m.log_time for m in all_messages)
    assert stats.message_end_time == max(m.log_time for m in all_messages)
    counts = {}
    for m in all_messages:
        counts[m.channel_id] = counts.get(m.channel_id, 0) + 1
    assert stats.channel_message_counts == counts
    for _, op, b in summary_records:
        if op in (Opcode.ATTACHMENT_INDEX, Opcode.METADATA_INDEX):
            index = parse(op, b)
            target, _ = by_offset[index.offset]
            assert target == (Opcode.ATTACHMENT if op == Opcode.ATTACHMENT_INDEX else Opcode.METADATA)
            assert 9 + len(by_offset[index.offset][1]) == index.length

    # The library's readers, indexed (also by topic, through the message indexes) and
    # streaming, with CRC checks, read the same messages.
    def key(item):
        _, channel, m = item
        return (channel.topic, m.log_time, m.publish_time, m.sequence, m.data)

    with open(s.path, "rb") as f:
        seeking = [key(x) for x in SeekingReader(f, validate_crcs=True).iter_messages(log_time_order=False)]
        for topic in S.TOPICS:
            f.seek(0)
            by_topic = [key(x) for x in SeekingReader(f).iter_messages(topics=[topic], log_time_order=False)]
            assert by_topic == [x for x in seeking if x[0] == topic]
    with open(s.path, "rb") as f:
        streaming = [key(x) for x in NonSeekingReader(f, validate_crcs=True).iter_messages()]
    assert seeking == streaming and len(seeking) == len(s.records)
    assert list(StreamReader(io.BytesIO(data), validate_crcs=True).records)  # no error


def _random_push(rng):
    from drivers.types import Action, PushReport

    def value():
        return float(rng.choice([0.0, -0.0, rng.normal(), 1e300, np.nan, np.inf, -np.inf]))

    return PushReport(
        action=Action.from_index(int(rng.integers(6))), contact=bool(rng.integers(2)),
        commanded_approach_mm=value(), commanded_push_mm=value(), commanded_retract_mm=value(),
        reached_approach_mm=value(), reached_push_mm=value(), reached_retract_mm=value(),
        approach_s=value(), push_s=value(), retract_s=value(),
        start_time_ns=int(rng.choice([0, int(rng.integers(1, 2**62))])),
        end_time_ns=int(rng.integers(0, 2**62)), moved_px=np.float64(value()),
    )


def _random_step(rng):
    from replay.records import StepRecord

    def small():
        return int(rng.choice([0, int(rng.integers(1, 10**6)), -1]))

    return StepRecord(
        episode=small(), step=np.int64(small()), global_step=small(), state=small(),
        action=int(rng.integers(6)), reward=float(rng.choice([0.0, 1.0, -0.0])),
        next_state=small(), terminal=np.bool_(rng.integers(2)),
        x_px=float(rng.choice([0.0, rng.normal() * 50])), y_px=float(rng.normal()),
        next_x_px=np.float32(rng.normal()), next_y_px=float(rng.choice([0.0, -0.0, 3.5])),
        frame_sequence=small(), next_frame_sequence=small(), time_ns=int(rng.integers(0, 2**62)),
    )


def test_push_and_step_bytes_are_schemas_whatever_came_before(tmp_path):
    # One recorder, many records in a row: its reused messages keep nothing of the last one.
    rng = np.random.default_rng(5)
    rec = SessionRecorder(tmp_path / "x.mcap", session_id="x")
    for _ in range(3000):
        report = _random_push(rng)
        episode, step = int(rng.choice([0, 7])), int(rng.integers(-5, 50))
        lost = bool(rng.integers(2))
        assert rec._push_bytes(report, episode, step, lost) == \
            S.push_to_message(report, episode, step, lost).SerializeToString()
        record = _random_step(rng)
        assert rec._step_bytes(record) == S.step_to_message(record).SerializeToString()
    rec.close()


def test_large_chunks_and_short_writes_still_make_the_same_file(tmp_path, monkeypatch):
    import os

    from replay import open_recording
    from replay import writer as W
    from replay_helpers import assert_same_records

    reference = write_session(tmp_path / "ref.mcap", episodes=(30, 20), steps_per_chunk=25)

    # A chunk of more than _IOV_MAX pieces goes out joined; a short writev is completed.
    calls = []

    def short_writev(fd, parts):
        calls.append(len(parts))
        data = b"".join(parts)
        return os.write(fd, data[: max(1, len(data) // 3)])

    monkeypatch.setattr(W, "_writev", short_writev)
    monkeypatch.setattr(W, "_IOV_MAX", 64)
    s = write_session(tmp_path / "run.mcap", episodes=(30, 20), steps_per_chunk=25)
    assert calls and max(calls) <= 64
    assert s.path.read_bytes() == reference.path.read_bytes()
    assert_same_records(open_recording(s.path), reference.records)


@pytest.mark.parametrize("options", [
    {}, {"fsync": True}, {"frame_format": "png"}, {"compression": "lz4"}, {"steps_per_chunk": 2},
    {"size_px": (128, 128)}, {"size_px": (1, 1)},
])
def test_write_full_step_writes_the_bytes_of_its_three_calls(tmp_path, options):
    three = write_session(tmp_path / "three.mcap", episodes=(4, 1, 3), **options)
    one = write_session(tmp_path / "one.mcap", episodes=(4, 1, 3), full_steps=True, **options)
    assert one.path.read_bytes() == three.path.read_bytes()
    assert one.step_end_offsets == three.step_end_offsets
    assert one.position == three.position


def test_write_full_step_refuses_what_its_three_calls_refuse(tmp_path):
    from drivers.types import Action, PushReport
    from replay.records import StepRecord

    def report(end_ns):
        return PushReport(action=Action.from_index(1), contact=True, commanded_approach_mm=1.0,
                          commanded_push_mm=1.0, commanded_retract_mm=0.0, reached_approach_mm=1.0,
                          reached_push_mm=1.0, reached_retract_mm=0.0, approach_s=0.1, push_s=0.1,
                          retract_s=0.1, start_time_ns=0, end_time_ns=end_ns, moved_px=0.5)

    def step(t_ns):
        return StepRecord(episode=0, step=0, global_step=0, state=1, action=1, reward=0.0,
                          next_state=2, terminal=False, x_px=1.0, y_px=1.0, next_x_px=1.0,
                          next_y_px=1.0, frame_sequence=0, next_frame_sequence=1, time_ns=t_ns)

    image = np.zeros((4, 4), np.uint8)
    rec = SessionRecorder(tmp_path / "x.mcap", session_id="x")
    rec.write_full_step(report(10), Frame(image, 20, 1), step(30), episode=0, step=0)
    with pytest.raises(ValueError, match="earlier than the last"):
        rec.write_full_step(report(25), Frame(image, 40, 2), step(50), episode=0, step=1)
    with pytest.raises(ValueError, match="outside 0..2"):
        rec.write_full_step(report(60), Frame(image, 70, 2**32), step(80), episode=0, step=2)
    with pytest.raises(ValueError, match="mono8"):
        rec.write_full_step(report(90), Frame(image.astype(np.int16), 100, 3), step(110),
                            episode=0, step=3)
    rec.close()
    with pytest.raises(ValueError, match="closed"):
        rec.write_full_step(report(200), Frame(image, 210, 4), step(220), episode=0, step=4)
