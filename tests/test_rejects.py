"""shared.rejects: counting, rate-limited logging, decode_or_count."""

from __future__ import annotations

import logging
import threading

import pytest

from shared.messages import MocapFrame, Subject, encode
from shared.rejects import RejectCounter, category_of, decode_or_count


def _frame_bytes() -> bytes:
    f = MocapFrame(frame_number=1, frame_rate_hz=100.0, timestamp_s=0.01,
                   subjects=[Subject(name="robot1", translation_mm=(1.0, 2.0, 3.0), rotation_quat_xyzw=(0, 0, 0, 1))])
    return encode(f)


def test_counts_by_category_snapshot_and_total():
    c = RejectCounter("t")
    assert c.total == 0 and c.snapshot() == {}
    assert c.count("occluded") == 1
    assert c.count("occluded", "robot3") == 2
    assert c.reject("bad_json: expected value") == "bad_json"
    assert c.reject("identity_swap") == "identity_swap"
    assert c.snapshot() == {"bad_json": 1, "identity_swap": 1, "occluded": 2}
    assert c.total == 4
    assert c["occluded"] == 2 and c["nothing"] == 0 and c.get("bad_json") == 1
    snap = c.snapshot()
    snap["occluded"] = 99  # a copy
    assert c["occluded"] == 2
    c.reset()
    assert c.total == 0


def test_category_of():
    assert category_of("wrong_schema: Input should be 1") == "wrong_schema"
    assert category_of("jump") == "jump"
    assert category_of("") == "unknown"


def test_logging_is_rate_limited(caplog):
    c = RejectCounter("bridge", first_n=3, every_k=10)
    with caplog.at_level(logging.WARNING, logger="shared.rejects"):
        for _ in range(25):
            c.count("bad_json", "garbage", "mocap/x/frames")
        c.count("jump", "robot 1")
    msgs = [r.getMessage() for r in caplog.records]
    bad = [m for m in msgs if "bad_json" in m]
    assert len(bad) == 5  # #1, #2, #3, #10, #20
    assert "[#1]" in bad[0] and "[#10]" in bad[3] and "[#20]" in bad[4]
    assert all("mocap/x/frames" in m and "garbage" in m for m in bad)
    assert "logged every 10" in bad[2]
    assert sum("jump" in m for m in msgs) == 1  # categories are limited separately
    assert c["bad_json"] == 25


def test_thread_safe_counting():
    c = RejectCounter(first_n=0, every_k=10**9)

    def work():
        for _ in range(2000):
            c.count("x")

    threads = [threading.Thread(target=work) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert c["x"] == 8000


def test_bad_arguments():
    with pytest.raises(ValueError):
        RejectCounter(every_k=0)


@pytest.mark.parametrize(
    "payload, category",
    [
        (b"\xff\xfe\x00", "bad_json"),
        (b"not json", "bad_json"),
        (_frame_bytes().replace(b'"v":1', b'"v":2', 1), "wrong_schema"),
        (_frame_bytes().replace(b"[1.0,2.0,3.0]", b"[NaN,2.0,3.0]"), "non_finite"),
        (_frame_bytes().replace(b"[1.0,2.0,3.0]", b"[1e999,2.0,3.0]"), "non_finite"),
        (b"{}", "invalid"),
        (_frame_bytes().replace(b'"frame_number":1', b'"frame_number":-1'), "invalid"),
    ],
)
def test_decode_or_count_rejects(payload, category, caplog):
    c = RejectCounter("t")
    with caplog.at_level(logging.WARNING, logger="shared.rejects"):
        assert decode_or_count(MocapFrame, payload, c, "k") is None
    assert c.snapshot() == {category: 1}
    assert any(category in r.getMessage() for r in caplog.records)


def test_decode_or_count_passes_good_messages():
    c = RejectCounter("t")
    msg = decode_or_count(MocapFrame, _frame_bytes(), c, "k")
    assert isinstance(msg, MocapFrame) and msg.subjects[0].translation_mm == (1.0, 2.0, 3.0)
    assert c.total == 0
