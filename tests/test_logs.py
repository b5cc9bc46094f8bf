"""Log lines are bounded: a value from a request or a bus message is clipped where it is logged
(logs.clip), and any field nobody clipped is cut by the formatter (issue 37, finding 7: an 8 MiB
message once made an 8 MiB log line, and a few rotated every earlier log away)."""

from __future__ import annotations

import json
import logging

from htnlift.common import codec
from htnlift.common.logs import MAX_LINE_FIELD_CHARS, JsonFormatter, TextFormatter, clip
from htnlift.common.messages import AgentPose


def test_clip_keeps_short_values_and_says_how_long_a_long_one_was(measured):
    assert clip("robot1") == "robot1"
    out = clip("x" * 10_000, 50)
    assert out.startswith("x" * 50) and "10000 characters" in out and len(out) < 100
    assert "4000000 bytes" in clip(b"\0" * 4_000_000, 20)
    measured("an untrusted value of 10,000 characters, or 4 MB of bytes, logged", f"clipped: {len(out)} characters")


def _record(**extra) -> logging.LogRecord:
    rec = logging.makeLogRecord({"name": "t", "levelname": "WARNING", "msg": "m" * 100_000})
    rec.__dict__.update(extra)
    return rec


def test_a_formatter_line_stays_bounded_whatever_a_field_holds(measured):
    rec = _record(key="k" * 8_000_000, error=["e" * 100] * 10_000)
    line = JsonFormatter("vision").format(rec)
    measured("a log record with an 8 MB field and a 1 MB list nobody clipped", f"a JSON line of {len(line)} characters")
    assert len(line) < 4 * MAX_LINE_FIELD_CHARS
    fields = json.loads(line)
    assert fields["key"].endswith("(8000000 characters)")
    text = TextFormatter("%(message)s").format(_record())
    assert len(text) < MAX_LINE_FIELD_CHARS + 100


def test_a_refused_bus_message_with_a_huge_schema_makes_a_short_log_line(measured):
    import msgpack

    raw = msgpack.unpackb(codec.encode(AgentPose(1, 2, 3, 4, 5)))
    payload = msgpack.packb(dict(raw, schema="s" * 4 * 1024 * 1024))
    try:
        codec.decode(payload)
    except codec.CodecError as exc:
        line = JsonFormatter("vision").format(_record(msg="dropped undecodable message", error=clip(exc)))
    assert len(line) < 2000
    measured(
        "a 4 MiB bus message refused for its schema, logged as the bus logs a dropped message",
        f"a log line of {len(line)} characters (main: 4 MiB)",
    )
