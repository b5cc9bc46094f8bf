"""Two hosts on one machine, driven through `deploy/two-host.sh` (from a checkout, as root): the
stack's namespace, the robot's, a stranger's; used by `htnlift bench robot` and by
tests/test_two_host.py. Every process it starts runs inside a namespace, and `close` kills them
all with the namespaces, whatever happened before."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path


def project_root() -> Path:
    return Path(__file__).resolve().parents[2]  # the checkout (deploy/ is not installed)


PROXY_ADDRESS = "198.18.0.11"  # the stack host's second address, where the delay proxy listens
STACK_ADDRESS = "198.18.0.1"
PROXIED_PORTS = "7447,50051,50052,50053"  # the router and the three services the robot calls


class LabError(RuntimeError):
    pass


def usable() -> str:
    """'' when this machine can make the lab, else why not."""
    if os.geteuid() != 0:
        return "network namespaces need root"
    if shutil.which("ip") is None:
        return "iproute2 (ip) is not installed"
    if not (project_root() / "deploy" / "two-host.sh").exists():
        return "deploy/two-host.sh is not here (run from a checkout)"
    return ""


class _Output:
    """A running command's stdout and stderr, read as they come, with when (monotonic and wall
    clock) its report began: the first line that opens a JSON object."""

    def __init__(self, process: subprocess.Popen) -> None:
        self.process = process
        self.report_at: float | None = None
        self.report_wall = 0.0
        self._out: list[str] = []
        self._err: list[str] = []
        self._readers = [
            threading.Thread(target=self._read_out, daemon=True),
            threading.Thread(target=lambda: self._err.append(process.stderr.read()), daemon=True),
        ]
        for reader in self._readers:
            reader.start()

    def _read_out(self) -> None:
        for line in self.process.stdout:
            if self.report_at is None and line.startswith("{"):
                self.report_at, self.report_wall = time.monotonic(), time.time()
            self._out.append(line)

    def wait(self, timeout_s: float) -> tuple[str, str]:
        """Its stdout and stderr once it has exited (killed after timeout_s)."""
        try:
            self.process.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.process.kill()
            self.process.wait(timeout=30)
        for reader in self._readers:
            reader.join(timeout=30)
        return "".join(self._out), "".join(self._err)


class TwoHostLab:
    def __init__(self, root: Path, alfred_root: Path, prefix: str | None = None) -> None:
        self.root = Path(root)
        self.script = project_root() / "deploy" / "two-host.sh"
        self.prefix = prefix or f"h{os.getpid() % 100000}-"  # two runs on one machine do not meet
        self.env = {
            **os.environ,
            "TWO_HOST_PREFIX": self.prefix,
            "PYTHON": sys.executable,
            "ALFRED_ROOT": str(alfred_root),
        }
        self.proxy: subprocess.Popen | None = None
        self.last_outage_s: float | None = None  # cut_mid_episode's: the first unanswered request to its report
        self.last_cut_log: list[str] = []  # cut_mid_episode's: the robot's warnings from 30 s before the cut

    def sh(self, *args: str, timeout_s: float = 300, check: bool = True) -> subprocess.CompletedProcess:
        p = subprocess.run(
            [str(self.script), *args],
            env=self.env,
            capture_output=True,
            text=True,
            timeout=timeout_s,
            cwd=project_root(),
        )
        if check and p.returncode:
            raise LabError(f"two-host.sh {args[0]} exited {p.returncode}: {p.stderr[-1500:] or p.stdout[-1500:]}")
        return p

    def open(self) -> TwoHostLab:
        self.sh("up", str(self.root))
        self.sh("stack", str(self.root), timeout_s=400)
        self.start_robot()
        return self

    def start_robot(self, timeout_s: float = 120) -> None:
        self.sh("robot", str(self.root))
        deadline = time.monotonic() + timeout_s
        while self.operator("health", "controller", check=False, timeout_s=60).returncode:
            if time.monotonic() > deadline:
                log = (self.root / "robot-controller.log").read_text()[-3000:]
                raise LabError(f"the robot's controller never served:\n{log}")
            time.sleep(2)

    def operator(self, *args: str, check: bool = False, timeout_s: float = 900) -> subprocess.CompletedProcess:
        """`htnlift ARGS` as the operator on the robot's host (its environment file, its loopback)."""
        return self.sh(*self.operator_command(*args), check=check, timeout_s=timeout_s)

    def robot_config(self):
        """The robot's controller's configuration, from its environment (robot.env) alone."""
        from ..common.config import load_config

        lines = (self.root / "robot.env").read_text().splitlines()
        return load_config(None, env=dict(line.split("=", 1) for line in lines if "=" in line))

    def operator_command(self, *args: str) -> list[str]:
        env = [line for line in (self.root / "operator.env").read_text().splitlines() if line]
        return ["exec", "robot", "env", *env, sys.executable, "-m", "htnlift.cli", *args]

    def robot_tx_bytes(self) -> int:
        """Bytes the robot's host has sent on its link."""
        p = self.sh("exec", "robot", "cat", "/sys/class/net/eth0/statistics/tx_bytes")
        return int(p.stdout.strip())

    def cut_mid_episode(self, run_args: tuple[str, ...], after_bytes: int = 8_000) -> tuple[dict, float, str]:
        """Start `htnlift run` as the operator, cut the robot's link once it has sent after_bytes
        (its connections made, its first frames going: the episode is under way), restore the link when the episode ends.
        Returns the run's JSON, the seconds from the cut to the report (its printing, not the
        command's exit: it draws its picture after), and its stderr; the
        seconds from the start of the retry budget that ended the episode (the request the link
        first left unanswered) to the report are in self.last_outage_s (None: none logged)."""
        cmd = [str(self.script), *self.operator_command(*run_args)]
        base = self.robot_tx_bytes()
        episode = subprocess.Popen(cmd, env=self.env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        run = _Output(episode)
        try:
            deadline = time.monotonic() + 300
            while self.robot_tx_bytes() - base < after_bytes:
                if episode.poll() is not None or time.monotonic() > deadline:
                    raise LabError(
                        f"the episode ended (or stalled) before it had sent {after_bytes} bytes: {run.wait(10)[0][-800:]}"
                    )
                time.sleep(0.1)
            cut_wall = time.time()  # before: calls fail the moment the link goes, within the command
            self.sh("link", "robot", "down")
            cut = time.monotonic()
            out, err = run.wait(300)
        finally:
            episode.kill()
            self.sh("link", "robot", "up", check=False)
        if run.report_at is None:
            raise LabError(f"the cut episode printed no report: {err[-1500:]}")
        # when the operator had the report: the command prints it before it draws the picture
        ended, ended_wall = run.report_at - cut, run.report_wall
        began = self.outage_began(cut_wall - 300.0, ended_wall)
        self.last_outage_s = None if began is None else ended_wall - began
        self.last_cut_log = self.robot_log_since(cut_wall - 30.0)
        return json.loads(out[out.index("{") :]), ended, err

    def outage_began(self, after_wall: float, before_wall: float) -> float | None:
        """When (wall clock) the retry budget began that the robot's controller last counted
        between the two times: its log's last "link not answering" (common.rpc.Link, once per
        budget) less how long that request had then gone unanswered. A cut during an outage
        already running (the link not answering again yet) is bound by that outage's budget."""
        from datetime import datetime

        found = None
        with open(self.root / "robot-controller.log", encoding="utf-8", errors="replace") as f:
            for line in f:
                if '"link not answering"' not in line:
                    continue
                try:
                    record = json.loads(line)
                    logged = datetime.fromisoformat(record["ts"].replace("Z", "+00:00")).timestamp()
                    began = logged - float(record.get("unanswered_s", 0.0))
                except (ValueError, KeyError, TypeError):
                    continue
                if after_wall <= logged <= before_wall:
                    found = began
        return found

    def robot_log_since(self, after_wall: float, limit: int = 20) -> list[str]:
        """The robot's controller's warnings and link records logged after a time: what a failed
        assertion on a cut shows (the last `limit`)."""
        from datetime import datetime

        lines: list[str] = []
        with open(self.root / "robot-controller.log", encoding="utf-8", errors="replace") as f:
            for line in f:
                try:
                    record = json.loads(line)
                    logged = datetime.fromisoformat(record["ts"].replace("Z", "+00:00")).timestamp()
                except (ValueError, KeyError, TypeError, AttributeError):
                    continue
                if logged >= after_wall and (record.get("level") != "info" or "link" in str(record.get("msg"))):
                    lines = [*lines[-(limit - 1) :], line.strip()[:400]]
        return lines

    def robot_process(self) -> dict:
        """The robot host's controller: its RSS and whether torch is loaded in it."""
        pids = subprocess.run(
            ["ip", "netns", "pids", f"{self.prefix}robot"], capture_output=True, text=True, timeout=30
        ).stdout.split()
        for pid in pids:
            try:
                cmdline = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
                if b"controller" not in cmdline or b"serve" not in cmdline:
                    continue
                status = Path(f"/proc/{pid}/status").read_text()
                maps = Path(f"/proc/{pid}/maps").read_text()
            except OSError:
                continue
            rss_kb = int(next(line.split()[1] for line in status.splitlines() if line.startswith("VmRSS:")))
            return {"pid": int(pid), "rss_mb": rss_kb / 1024, "torch": "libtorch" in maps}
        raise LabError("no controller runs on the robot's host")

    def through_proxy(self, delay_ms: float, loss: float = 0.0) -> None:
        """The robot reaches the stack through a proxy adding delay_ms of round trip (0: directly);
        its controller is restarted, so every connection goes the new way."""
        self.sh("stop", "robot")
        if self.proxy is not None:
            self.proxy.terminate()
            self.proxy.wait(10)
            self.proxy = None
        if delay_ms or loss:
            cmd = [str(self.script), "exec", "stack", sys.executable, str(project_root() / "deploy" / "delay_proxy.py")]
            cmd += ["--listen", PROXY_ADDRESS, "--target", STACK_ADDRESS, "--ports", PROXIED_PORTS]
            cmd += ["--delay-ms", str(delay_ms), "--loss", str(loss)]
            self.proxy = subprocess.Popen(
                cmd, env=self.env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
            )
            line = self.proxy.stdout.readline() if self.proxy.stdout else ""
            if not line.startswith("delay_proxy:"):
                self.proxy.kill()
                rest = self.proxy.communicate(timeout=10)[0]
                raise LabError(f"the delay proxy did not start: {line}{rest[-1500:]}")
        self.sh("via", "robot", PROXY_ADDRESS if (delay_ms or loss) else STACK_ADDRESS)
        self.start_robot()

    def eval_through_robot(self, data: Path, limit: int, out: Path) -> dict:
        """`htnlift eval --through-stack` as the operator on the robot's host."""
        p = self.operator("eval", "--data", str(data), "--limit", str(limit), "--through-stack", "--json", str(out))
        if not out.exists():
            raise LabError(f"eval through the robot wrote nothing: {p.stderr[-1500:]}")
        return json.loads(out.read_text())

    def namespaces(self) -> list[str]:
        out = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout
        return [line.split()[0] for line in out.splitlines() if line.startswith(self.prefix)]

    def close(self) -> None:
        if self.proxy is not None:
            self.proxy.kill()
        self.sh("down", str(self.root), check=False)

    def __enter__(self) -> TwoHostLab:
        try:
            return self.open()
        except BaseException:
            self.close()
            raise

    def __exit__(self, *exc) -> None:
        self.close()
