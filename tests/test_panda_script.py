"""PANDA's script as it runs, with stand-in programs for its three binaries (review of issue 37,
finding 4): a step's own exit status is not reported as a signal (a C++ `return -1` is status
255, not signal 127), the failed step and its log's tail are named for a signal too, a hard
limit the planner already has lower is kept rather than failing every search, and a search is
refused when its temporary directory cannot hold its files."""

from __future__ import annotations

import resource
import subprocess
import sys
from pathlib import Path

import pytest

from htnlift.planner.backends import ERROR
from htnlift.planner.backends.panda import BINARIES, PandaBackend, interpret_run, limits_prefix


def _bins(tmp_path: Path, **scripts: str) -> dict[str, str]:
    """Stand-ins for PANDA's binaries: a shell script each (default: exit 0)."""
    out = {}
    for name in BINARIES:
        path = tmp_path / name
        path.write_text("#!/bin/bash\n" + scripts.get(name, "exit 0") + "\n")
        path.chmod(0o755)
        out[name] = str(path)
    return out


@pytest.mark.parametrize(
    "scripts, named",
    [
        (
            {"pandaPIparser": "echo 'syntax error at line 3' >&2; exit 255"},
            "PANDA's parser exited with an error (status 255): syntax error at line 3",
        ),
        (
            {"pandaPIgrounder": "echo 'grounding failed'; exit 1"},
            "PANDA's grounder exited with an error (status 1): grounding failed",
        ),
        ({"pandaPIengine": "echo 'out of nodes'; kill -SEGV $$"}, "PANDA's engine was ended by a segmentation fault"),
    ],
)
def test_a_failed_step_is_named_with_its_own_status_and_log(tmp_path, scripts, named):
    work = tmp_path / "bin"
    work.mkdir()
    out = PandaBackend(_bins(work, **scripts), memory_mib=256, file_mib=16).solve_text("(d)", "(p)", timeout_s=10)
    assert out.outcome == ERROR and named in out.reason, out.reason
    if "segmentation" in named:
        assert "out of nodes" in out.reason  # the log's tail for a signal too


def test_status_255_is_no_signal_and_a_status_line_names_its_step():
    assert "signal" not in interpret_run(255, {}, "", 0.1).reason
    assert "status 255" in interpret_run(255, {}, "", 0.1).reason
    out = interpret_run(139, {"engine": "bad alloc"}, "", 0.1, status="engine 139\n")
    assert (
        out.reason == "PANDA's engine was ended by a segmentation fault: out of memory under "
        "planner.child_memory_mib, or a crash: bad alloc"
    )


def test_a_lower_hard_limit_is_kept_and_the_script_still_starts(tmp_path):
    """A container started with a lower hard address-space limit: every search exited 105."""
    hard_kib = 3 << 20  # 3 GiB: enough for bash, below the 4 GiB asked for
    code = (
        "import resource, subprocess, sys\n"
        f"resource.setrlimit(resource.RLIMIT_AS, ({hard_kib * 1024}, {hard_kib * 1024}))\n"
        "from htnlift.planner.backends.panda import limits_prefix\n"
        "script = limits_prefix(4096, 10, 16) + 'ulimit -H -v'\n"
        "out = subprocess.run(['bash', '-c', script], capture_output=True, text=True)\n"
        "print(out.returncode, out.stdout.strip())\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=20)
    assert out.stdout.split() == ["0", str(hard_kib)], (out.stdout, out.stderr[-2000:])
    if resource.getrlimit(resource.RLIMIT_AS)[1] == resource.RLIM_INFINITY:
        assert limits_prefix(4096, 10, 16).startswith(f"ulimit -v {4096 * 1024} ")


def test_a_search_is_refused_when_its_temp_dir_cannot_hold_its_files(tmp_path, monkeypatch):
    import shutil

    from htnlift.planner.backends import panda

    monkeypatch.setattr(panda.shutil, "disk_usage", lambda p: shutil._ntuple_diskusage(1 << 30, 1 << 30, 10 << 20))
    out = PandaBackend(_bins(tmp_path), file_mib=16).solve_text("(d)", "(p)", timeout_s=5)
    assert out.outcome == ERROR and "not enough free space" in out.reason and "child_file_mib" in out.reason
