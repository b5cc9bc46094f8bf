"""Paths that arrive in requests, confined: a path a caller names is resolved (symlinks and `..`
followed) and must fall inside one of the configured roots, be of the kind asked for, and a
file must be no larger than its cap. Each refusal says why, with a reason code."""

from __future__ import annotations

import re
import stat
from pathlib import Path

from .logs import clip

# an absolute path in a message: a slash that starts a word (not one inside a key, a URL or "1/2")
_ABSOLUTE_PATH = re.compile(r"(?<![\w:/.~-])/[^\s'\"()<>,;|\[\]{}]*")


def public_text(text: str) -> str:
    """text as a refusal or a reason may carry it to a caller: every absolute path cut to its last
    part (`.../domain.hddl`), so no answer names a server's directories or temp files. The one
    helper every service's error details pass through (rpc.py applies it to every abort)."""

    def short(m: re.Match[str]) -> str:
        tail = m.group(0).rstrip("/").rsplit("/", 1)[-1]
        return f".../{tail}" if tail else "/"

    return _ABSOLUTE_PATH.sub(short, text)


MAX_PUBLIC_DETAIL_CHARS = 2000  # of an error's text as a caller reads it


def public_error(text: str) -> str:
    """An error's text for a caller: public_text, clipped to MAX_PUBLIC_DETAIL_CHARS (the form
    every refusal, search reason and job error takes)."""
    return clip(public_text(text), MAX_PUBLIC_DETAIL_CHARS)


class PathRefused(ValueError):
    """`code`: outside_roots | not_found | not_a_file | not_a_directory | too_large | bad_name."""

    def __init__(self, code: str, message: str) -> None:
        super().__init__(f"{code}: {message}")
        self.code = code


def confine(
    path: str | Path, roots: list[Path], *, kind: str = "file", max_bytes: int = 0, must_exist: bool = True
) -> Path:
    """path resolved, inside a root; kind: file | dir; max_bytes: a file's cap (0 = none)."""
    text = str(path)
    if not text or "\x00" in text or len(text) > 4096:
        raise PathRefused("bad_name", "an empty, overlong or NUL-bearing path")
    resolved = Path(text).expanduser().resolve()
    real_roots = [r.resolve() for r in roots]
    if not any(resolved == r or resolved.is_relative_to(r) for r in real_roots):
        raise PathRefused("outside_roots", f"{text} is outside the directories requests may name (request_roots)")
    try:
        st = resolved.stat()
    except FileNotFoundError:
        if must_exist:
            raise PathRefused("not_found", f"{text} does not exist") from None
        return resolved
    except OSError as exc:
        raise PathRefused("not_found", f"{text}: {exc.strerror}") from None
    if kind == "dir" and not stat.S_ISDIR(st.st_mode):
        raise PathRefused("not_a_directory", f"{text} is not a directory")
    if kind == "file":
        if not stat.S_ISREG(st.st_mode):  # /dev/zero, a FIFO, a directory
            raise PathRefused("not_a_file", f"{text} is not a regular file")
        if max_bytes and st.st_size > max_bytes:
            raise PathRefused("too_large", f"{text} is {st.st_size} bytes; at most {max_bytes}")
    return resolved


def checked_name(name: str, pattern: re.Pattern[str], what: str) -> str:
    """A name that will be joined into a path (a version, a file): it must match pattern whole."""
    if not isinstance(name, str) or len(name) > 64 or not pattern.fullmatch(name):
        raise PathRefused("bad_name", f"{what} {name[:64]!r} does not match {pattern.pattern}")
    return name
