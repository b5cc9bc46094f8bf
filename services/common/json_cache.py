"""JSON caches of derived data (priors, names, keyphrases): read back as data, never as code;
a file that is missing, truncated or malformed reads as absent, so the caller derives it again;
written whole under a temporary name, fsynced and renamed into place."""

from __future__ import annotations

import json
import logging
import os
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
