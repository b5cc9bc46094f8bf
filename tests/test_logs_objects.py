"""The formatter's backstop clips any field, not only strings and containers (review of issue 37,
finding 18): an exception or bytes passed in `extra` went through json.dumps(default=str) whole."""

from __future__ import annotations

import json
import logging

from htnlift.common.logs import MAX_LINE_FIELD_CHARS, JsonFormatter


def test_an_exception_or_bytes_in_a_log_field_is_clipped():
    rec = logging.makeLogRecord({"name": "t", "levelname": "WARNING", "msg": "m"})
    rec.__dict__.update(error=ValueError("e" * 1_000_000), raw=b"\0" * 1_000_000, n=3, ok=True, none=None)
    line = JsonFormatter("vision").format(rec)
    assert len(line) < 4 * MAX_LINE_FIELD_CHARS
    fields = json.loads(line)
    assert fields["n"] == 3 and fields["ok"] is True and fields["none"] is None
    assert fields["error"].startswith("eee") and "characters" in fields["error"]
