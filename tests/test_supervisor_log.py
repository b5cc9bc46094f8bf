"""The supervisor's own output through its log pipe (review of issue 37, finding 5): the thread
draining the pipe once died on the first error writing the log (a full disk, a failed rename),
and every later line then blocked the supervisor once the pipe filled; and, a daemon never
joined, it lost the last lines at exit, a final traceback included. Each case is a real
process writing through `log_own_output_to`, as `supervise --log` does."""

from __future__ import annotations

import subprocess
import sys

from .helpers import PROJECT_ROOT, clean_env

PRELUDE = (
    "import os, sys\n"
    "from pathlib import Path\n"
    "from htnlift.stack import supervisor\n"
    "own = supervisor.log_own_output_to(Path(sys.argv[1]), 4096, 2)\n"
)


def _run(code: str, log, timeout_s: float = 20) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-c", PRELUDE + code, str(log)],
        cwd=PROJECT_ROOT,
        env=clean_env(),
        capture_output=True,
        text=True,
        timeout=timeout_s,  # a blocked writer (its pipe undrained) fails here
    )


def test_the_log_keeps_draining_when_rotation_fails_and_keeps_the_last_lines(tmp_path):
    log = tmp_path / "logs" / "supervisor.log"
    code = (
        "real = os.replace\n"
        "def failing(a, b):\n"
        "    raise OSError(28, 'No space left on device')\n"
        "os.replace = failing\n"
        "for i in range(3000):\n"  # 300 KB, far past the 64 KiB a pipe holds, every rotation failing
        "    print('during', i, 'x' * 80, flush=True)\n"
        "os.replace = real\n"
        # 1.8 KB after it, under the 4 KiB a file holds: whatever the pump's chunks, the file with
        # the last failed-rotation line is rotated at most once more, so it is kept (with 100
        # lines, 9 KB, it was rotated out of the 3 files kept whenever the chunks fell one way)
        "for i in range(20):\n"
        "    print('after', i, 'y' * 80, flush=True)\n"
        "print('last words', file=sys.stderr, flush=True)\n"  # exits at once: no sleep for the pump
    )
    out = _run(code, log)
    assert out.returncode == 0, out.stderr[-2000:]
    texts = "".join(p.read_text() for p in log.parent.iterdir())
    assert "during 2999" in texts and "after 19" in texts and "last words" in texts


def test_a_failed_write_drops_and_is_noted_and_a_final_traceback_reaches_the_log(tmp_path):
    log = tmp_path / "logs" / "supervisor.log"
    code = (
        "print('before', flush=True)\n"
        "import time; time.sleep(0.3)\n"
        "own.sink._fh.close()\n"  # the log's file closed under it: its next write fails
        "print('lost', flush=True)\n"
        "time.sleep(0.3)\n"
        "print('later', flush=True)\n"
        "raise RuntimeError('the supervisor fell over')\n"
    )
    out = _run(code, log)
    assert out.returncode == 1
    text = log.read_text()
    assert "before" in text and "later" in text and "bytes of log dropped" in text
    assert "RuntimeError: the supervisor fell over" in text  # written at exit, after the pump's last read


def test_a_log_rotates_only_at_line_ends_whatever_the_chunks(tmp_path):
    """The pump reads the pipe in chunks that end anywhere; a rotation in the middle of a line
    once split "during 2999 ..." across two files (the test above failed on CI for it)."""
    from htnlift.stack.supervisor import RotatingLog

    path = tmp_path / "child.log"
    sink = RotatingLog(path, 1000, 50)
    lines = b"".join(b"line %04d %s\n" % (i, b"z" * (i % 37)) for i in range(400))
    endless = b"unended " * 500  # a line that never ends still rotates, at twice max_bytes
    stream = lines + endless
    for start in range(0, len(stream), 97):  # chunks of 97 bytes: almost every one ends mid-line
        sink.write(stream[start : start + 97])
    sink.close()

    def age(p):  # child.log.12 is the oldest of these, child.log the newest
        return int(p.suffix[1:]) if p.suffix[1:].isdigit() else 0

    files = sorted(tmp_path.iterdir(), key=age, reverse=True)
    assert len(files) > 10 and all(p.stat().st_size < 2000 + 97 for p in files)
    assert b"".join(p.read_bytes() for p in files) == stream  # nothing lost, nothing doubled
    with_lines = [p for p in files if b"line " in p.read_bytes()]
    for p in with_lines[:-1]:  # the last holds the first bytes of the endless line as well
        assert p.read_bytes().endswith(b"\n"), p.name
