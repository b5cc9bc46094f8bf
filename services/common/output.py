"""Writing what a tool reports: JSON files replaced atomically, so a crash never leaves half a
report where a whole one stood."""

from __future__ import annotations

import json
import os
from pathlib import Path


def write_json(path: str | Path | None, data: object) -> None:
    """Write data as indented JSON to path (nothing when path is empty), creating its folder."""
    if not path:
        return
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_suffix(out.suffix + f".{os.getpid()}.tmp")  # two writers never share a temp file
    tmp.write_text(json.dumps(data, indent=2))
    os.replace(tmp, out)
