"""A wheel built from the checkout works on its own: the build backend puts the gRPC stubs in
it, the package imports as `htnlift` from outside the source tree, the stack comes up from it,
an in-process tool runs from it, and nothing is written inside site-packages (relative paths
resolve against the working directory, never the installed code)."""

from __future__ import annotations

import json
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest

from .alfred import ALFRED_ROOT, VALID_SEEN, needs_alfred
from .helpers import PROJECT_ROOT, clean_env, write_stack_config

pytestmark = [needs_alfred, pytest.mark.timeout(900)]


def _files(root: Path) -> set[str]:
    return {str(p.relative_to(root)) for p in root.rglob("*") if "__pycache__" not in p.parts}


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    """(python, bin dir, site-packages) of a fresh venv holding the wheel; the dependencies come
    from this venv's site-packages on the path (not as a site dir: its editable install of
    htnlift stays out)."""
    tmp = tmp_path_factory.mktemp("wheel")
    build = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-w", str(tmp), str(PROJECT_ROOT)],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert build.returncode == 0, build.stderr[-2000:]
    (wheel,) = tmp.glob("htnlift-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    assert "htnlift/common/pb/common_pb2.py" in names and "htnlift/common/pb/planner_pb2_grpc.py" in names
    assert not any(n.startswith("services/") for n in names)
    venv = tmp / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True, timeout=120)
    python = venv / "bin" / "python"
    site = Path(
        subprocess.run(
            [str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
            capture_output=True,
            text=True,
            check=True,
        ).stdout.strip()
    )
    (site / "_htnlift_deps.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    inst = subprocess.run(
        [sys.executable, "-m", "pip", "--python", str(python), "install", "--no-deps", str(wheel)],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert inst.returncode == 0, inst.stderr[-2000:]
    return python, venv / "bin", site


def test_the_wheel_runs_the_tools_and_the_stack_writing_nothing_inside_site_packages(installed, tmp_path):
    python, bindir, site = installed
    before = _files(site)
    env = clean_env(HTNLIFT_ALFRED_ROOT=str(ALFRED_ROOT))
    where = subprocess.run(
        [str(python), "-c", "import htnlift; print(htnlift.__file__)"],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
    )
    assert where.stdout.strip().startswith(str(site)), where.stdout + where.stderr

    helped = subprocess.run([str(bindir / "htnlift"), "--help"], cwd=tmp_path, env=env, capture_output=True, text=True)
    assert helped.returncode == 0 and "plan-eval" in helped.stdout

    from .helpers import learned_domains

    domains = learned_domains()
    out = tmp_path / "plan-eval.json"
    run = subprocess.run(
        [
            str(bindir / "htnlift"),
            "plan-eval",
            "--domains",
            str(domains),
            "--data",
            str(VALID_SEEN),
            "--limit",
            "2",
            "--json",
            str(out),
        ],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert run.returncode == 0, run.stderr[-2000:]
    assert json.loads(out.read_text())["episodes"] == 2

    path, cfg = write_stack_config(tmp_path, alfred_root=str(ALFRED_ROOT), planner={"domains": str(domains)})
    cli = [str(bindir / "htnlift"), "--config", str(path)]
    try:
        up = subprocess.run([*cli, "up"], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
        assert up.returncode == 0, up.stdout[-2000:] + up.stderr[-2000:]
        status = json.loads(
            subprocess.run([*cli, "status", "--json"], cwd=tmp_path, env=env, capture_output=True, text=True).stdout
        )
        assert all(s["healthy"] for s in status["services"]) and len(status["services"]) == 5
    finally:
        down = subprocess.run([*cli, "down"], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120)
    assert down.returncode == 0, down.stderr[-2000:]
    assert _files(site) == before, sorted(_files(site) ^ before)
    assert (tmp_path / "run").is_dir()  # the run dir is where the config says, under the working directory's tree
