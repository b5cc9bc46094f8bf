"""`htnlift certs` (review of issue 37, finding 9): it runs with a secured configuration whose
certificates do not exist yet (the usual order: write the config, then make the certificates),
adding a holder later replaces none of the keys already deployed (unless --force), and keys are
never readable by others. The real CLI in a subprocess, with openssl."""

from __future__ import annotations

import shutil
import stat
import subprocess
import sys

import pytest

from .helpers import PROJECT_ROOT, clean_env

pytestmark = pytest.mark.skipif(shutil.which("openssl") is None, reason="openssl missing")


def _certs(certs, *args: str) -> subprocess.CompletedProcess:
    env = clean_env(
        HTNLIFT_TLS__ENABLED="true",  # a secured config naming files not made yet
        HTNLIFT_TLS__CA_FILE=str(certs / "ca.pem"),
        HTNLIFT_TLS__CERT_FILE=str(certs / "stack.pem"),
        HTNLIFT_TLS__KEY_FILE=str(certs / "stack.key"),
    )
    argv = [sys.executable, "-m", "htnlift.cli", "certs", str(certs), *args]
    return subprocess.run(argv, cwd=PROJECT_ROOT, env=env, capture_output=True, text=True, timeout=60)


def test_certs_runs_under_a_secured_config_and_keeps_existing_keys(tmp_path):
    certs = tmp_path / "certs"
    out = _certs(certs, "--hosts", "stack", "--days", "2")
    assert out.returncode == 0, out.stdout + out.stderr
    for name in ("ca", "stack", "operator"):
        assert stat.S_IMODE((certs / f"{name}.key").stat().st_mode) == 0o600, name
    keys = {n: (certs / f"{n}.key").read_bytes() for n in ("stack", "operator")}
    out = _certs(certs, "--hosts", "stack", "--robots", "robot1", "--days", "2")  # a robot added later
    assert out.returncode == 0, out.stdout + out.stderr
    assert {n: (certs / f"{n}.key").read_bytes() for n in keys} == keys and (certs / "robot1.pem").is_file()
    assert "stack:" in out.stdout and "kept" in out.stdout
    out = _certs(certs, "--hosts", "stack", "--force", "--days", "2")
    assert out.returncode == 0 and (certs / "stack.key").read_bytes() != keys["stack"]
