"""JSON caches of derived data (priors, names, keyphrases): read back as data, never as code;
a file that is missing, truncated or malformed reads as absent, so the caller derives it again;
written whole under a temporary name, fsynced and renamed into place."""

from __future__ import annotations

import json
import logging
import os
import time
from pathlib import Path
from typing import Any

log = logging.getLogger("htnlift.cache")


def read_json_cache(path: Path | None, expect: type = dict) -> Any | None:
    """The cached value, or None when there is none or it cannot be used (logged)."""
    if path is None or not path.exists():
        return None
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, ValueError, RecursionError) as exc:
        log.warning("cache %s is unreadable; deriving it again: %s", path, exc)
        return None
    if not isinstance(data, expect):
        log.warning("cache %s holds a %s, not a %s; deriving it again", path, type(data).__name__, expect.__name__)
        return None
    return data


def write_json_cache(path: Path, data: Any, indent: int | None = None) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    with open(tmp, "w") as f:
        f.write(json.dumps(data, indent=indent))
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def fill_cache(
    keys,
    compute,
    cache: dict,
    cache_file: Path | None,
    *,
    concurrency: int = 1,
    desc: str = "",
    progress: bool = False,
    save_every: int = 20,
    save_interval_s: float = 2.0,
    valid=lambda value: True,
) -> int:
    """cache[k] = compute(k) for each distinct key not cached yet, `concurrency` calls in flight
    (a batching backend such as vLLM serves them together), the file rewritten after every
    `save_every` answers (but not within `save_interval_s` of the last write) and on any failure,
    so a crash loses at most that many answers or that many seconds of them: answers that come in
    milliseconds (the word rules) would otherwise rewrite a growing file thousands of times,
    which took half a minute for train's goals. Returns how many were computed. A cached value
    that is not `valid` (the file is input: anyone may have written it) is computed again."""
    from concurrent.futures import FIRST_COMPLETED, ThreadPoolExecutor, wait

    from tqdm import tqdm

    if concurrency < 1:
        raise ValueError(f"concurrency must be at least 1, not {concurrency}")
    todo = [k for k in dict.fromkeys(keys) if k not in cache or not valid(cache[k])]
    done = saved = 0
    saved_at = time.monotonic()

    def save() -> None:
        nonlocal saved, saved_at
        if cache_file is not None and done > saved:
            write_json_cache(cache_file, cache)
            saved, saved_at = done, time.monotonic()

    bar = tqdm(total=len(todo), desc=desc, unit="item", disable=not progress)
    pending: dict = {}
    it = iter(todo)
    try:
        with ThreadPoolExecutor(max_workers=concurrency) as pool:
            while True:
                while len(pending) < concurrency:  # at most `concurrency` calls queued: bounded
                    k = next(it, None)
                    if k is None:
                        break
                    pending[pool.submit(compute, k)] = k
                if not pending:
                    break
                finished, _ = wait(pending, return_when=FIRST_COMPLETED)
                for f in finished:
                    cache[pending.pop(f)] = f.result()
                    done += 1
                    bar.update(1)
                    if done - saved >= save_every and time.monotonic() - saved_at >= save_interval_s:
                        save()
    finally:
        bar.close()
        save()
    return done
