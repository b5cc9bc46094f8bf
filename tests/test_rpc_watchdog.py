"""The read watchdog keeps no honest call's context while one long deadline waits at the top of
its heap (review of issue 37, finding 19): disarmed entries left only when they reached the top,
so about rate x read_timeout_s of them stayed referenced."""

from __future__ import annotations

import gc
import threading
import weakref

from htnlift.common.rpc import _Watchdog


def test_disarmed_deadlines_are_dropped_while_a_long_one_waits():
    dog = _Watchdog()
    fired = threading.Event()
    dog.arm(60.0, fired.set)  # a stalled call's deadline, a minute away, at the top

    class Context:
        def cancel(self) -> None:
            pass

    refs = []
    for _ in range(10_000):  # honest calls: armed, then their message came
        ctx = Context()
        refs.append(weakref.ref(ctx))
        dog.disarm(dog.arm(10.0, ctx.cancel))
        del ctx
    gc.collect()
    assert sum(r() is not None for r in refs) < 200 and len(dog._heap) < 200
    assert not fired.is_set()
