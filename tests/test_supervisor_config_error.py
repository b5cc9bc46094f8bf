"""A service whose configuration cannot be used exits 2 and the supervisor leaves it stopped,
saying why (review of issue 37, findings 10 and 14): it exited 1 and was restarted into a crash
loop, though the same configuration fails the same way each time. A real `htnlift serve
vision` under the real Supervisor (its router a stand-in that only sleeps)."""

from __future__ import annotations

import time

from htnlift.stack.supervisor import Supervisor

from .helpers import wait_until, write_stack_config


def test_a_service_with_a_configuration_error_is_left_stopped_not_restarted(tmp_path):
    # a bus setting the service refuses at start (bus.connect_timeout_s above its maximum)
    path, cfg = write_stack_config(tmp_path, bus={"connect_timeout_s": 100000}, supervisor={"backoff_max_s": 0.2})
    sup = Supervisor(cfg, str(path), names=("vision",))
    router, vision = sup.children
    router.argv = ["sleep", "60"]
    try:
        sup.step()
        proc = vision.proc
        wait_until(lambda: proc.poll() is not None, 25, "vision exited")
        assert proc.returncode == 2
        sup.step()
        time.sleep(0.5)  # past any backoff
        sup.step()
        assert vision.proc is None and vision.state == "stopped" and vision.restarts == 0
        assert "configuration error" in vision.last_exit
        assert "configuration error" in vision.log_path.read_text()
    finally:
        sup.stop_children()
