"""The protobuf schema: committed generated code, conversions, PNG, hashes."""

from __future__ import annotations

import hashlib

import numpy as np
import pytest

from replay import SCHEMA_VERSION, SnapshotRecord
from replay import schema as S
from replay.proto import GENERATED_FILE, PROTO_FILE, compile_proto
from replay.proto import microbench_recording_pb2 as pb


def test_regenerating_the_protobuf_module_gives_the_committed_file(tmp_path):
    pytest.importorskip("grpc_tools", reason="grpcio-tools (protoc) is a development dependency")
    generated = compile_proto(tmp_path)
    assert generated.read_bytes() == GENERATED_FILE.read_bytes(), (
        f"{GENERATED_FILE.name} is stale: regenerate it from {PROTO_FILE.name} "
        "with replay.proto.compile_proto()"
    )


def test_topics_and_names():
    assert S.TOPICS == ("/camera/image", "/bench/push", "/session/step", "/session/episode",
                        "/learner/snapshot")
    assert S.schema_name(S.TOPIC_FRAME) == "foxglove.RawImage"
    assert S.schema_name(S.TOPIC_FRAME, "png") == "foxglove.CompressedImage"
    assert S.schema_name(S.TOPIC_STEP) == "microbench.Step"
    assert S.schema_name(S.TOPIC_SNAPSHOT) == "microbench.LearnerSnapshot"
    assert SCHEMA_VERSION == 2 and S.READABLE_SCHEMA_VERSIONS == (1, 2)


def test_numeric_fields_are_plain_scalars():
    # viewers plot plain numeric fields; no nested messages or repeated fields in ours
    for cls in (pb.Push, pb.Step, pb.Episode, pb.LearnerSnapshot):
        for f in cls.DESCRIPTOR.fields:
            assert f.message_type is None, (cls, f.name)
            assert not f.is_repeated, (cls, f.name)


@pytest.mark.parametrize("shape", [(1, 1), (10, 12), (128, 128), (3, 300)])
def test_png_is_lossless(shape):
    image = np.random.default_rng(0).integers(0, 256, size=shape, dtype=np.uint8)
    assert np.array_equal(S.decode_png(S.encode_png(image)), image)


def test_png_is_a_real_png():
    cv2 = pytest.importorskip("cv2")
    image = np.random.default_rng(1).integers(0, 256, size=(20, 30), dtype=np.uint8)
    decoded = cv2.imdecode(np.frombuffer(S.encode_png(image), np.uint8), cv2.IMREAD_UNCHANGED)
    assert np.array_equal(decoded, image)


def test_png_decoder_rejects_what_it_did_not_write():
    with pytest.raises(ValueError):
        S.decode_png(b"GIF89a")
    data = bytearray(S.encode_png(np.zeros((4, 4), np.uint8)))
    data[-20] ^= 0xFF
    with pytest.raises(ValueError):
        S.decode_png(bytes(data))


def test_snapshot_hash_is_sha256_of_float64_c_order_bytes():
    q = np.arange(12, dtype=np.float32).reshape(4, 3).T  # not float64, not C-ordered
    snap = SnapshotRecord(episode=1, global_step=2, q=q, time_ns=3)
    expected = hashlib.sha256(np.ascontiguousarray(q, dtype=np.float64).tobytes()).hexdigest()
    assert snap.q_sha256 == expected
    msg = S.snapshot_to_message(snap)
    assert msg.q_sha256 == expected and (msg.n_states, msg.n_actions) == (3, 4)
    assert S.message_to_snapshot(msg) == snap
    assert not snap.q.flags.writeable


def test_snapshot_equality_is_bitwise():
    a = SnapshotRecord(episode=0, global_step=0, q=np.zeros((2, 2)), time_ns=0)
    b = SnapshotRecord(episode=0, global_step=0, q=np.zeros((2, 2)), time_ns=0)
    c = SnapshotRecord(episode=0, global_step=0, q=np.full((2, 2), -0.0), time_ns=0)
    assert a == b and a != c
