"""Loaded domains: each HDDL file parsed once (cached by its hash), its roles and tools read
off its top task and methods, ready to receive problems as unified-planning objects."""

from __future__ import annotations

import logging
import threading
from dataclasses import dataclass
from pathlib import Path

from ..common.alfred import Ontology
from ..common.alfred.hddl import ROLES, TOP_TASK
from ..common.domain_store import (
    MANIFEST,
    VERSION_NAME,
    DomainStoreError,
    DomainVersion,
    resolve,
    sha256_file,
    version_number,
)
from .problem import DomainInfo, ProblemIR

log = logging.getLogger(__name__)


class DomainError(ValueError):
    """A domain file that cannot be used (does not parse, lacks the top task, ...)."""


def _quiet_up():
    import unified_planning.shortcuts as ups

    ups.get_environment().credits_stream = None


@dataclass
class LoadedDomain:
    info: DomainInfo
    path: Path
    text: str
    sha256: str
    base: object  # unified_planning HierarchicalProblem: the domain, no objects

    def to_up(self, ir: ProblemIR):
        from unified_planning.model import Object

        p = self.base.clone()
        objs = {}
        for name, typ in ir.objects:
            objs[name] = Object(name, p.user_type(typ))
            p.add_object(objs[name])
        for pred, args in ir.init:
            p.set_initial_value(p.fluent(pred)(*(objs[a] for a in args)), True)
        for pred, args in ir.goals:
            p.add_goal(p.fluent(pred)(*(objs[a] for a in args)))
        name, args = ir.task
        p.task_network.add_subtask(p.get_task(name), *(objs[a] for a in args))
        return p


def parse_domain(path: Path, task_type: str, ontology: Ontology) -> LoadedDomain:
    from unified_planning.io import PDDLReader

    _quiet_up()
    text = path.read_text()
    try:
        base = PDDLReader().parse_problem(str(path))
    except Exception as exc:  # the reader raises many kinds; all mean "not a usable HDDL domain"
        raise DomainError(
            f"{path}: does not parse as HDDL: {str(exc).splitlines()[0][:300] if str(exc) else type(exc).__name__}"
        ) from None
    try:
        top = base.get_task(TOP_TASK)
    except Exception:
        raise DomainError(f"{path}: no top task `{TOP_TASK}`") from None
    roles = tuple(p.name for p in top.parameters)
    unknown = [r for r in roles if r not in ROLES]
    if unknown:
        raise DomainError(f"{path}: top task parameters {unknown} are not roles ({', '.join(ROLES)})")
    by_type = {c.lower(): c for c in ontology.world_classes}
    tools = set()
    for m in base.methods:
        for p in m.parameters:
            t = p.type.name if hasattr(p.type, "name") else str(p.type)
            if t != "thing" and t in by_type:
                tools.add(by_type[t])
    info = DomainInfo(path.stem, task_type, roles, frozenset(tools))
    return LoadedDomain(info, path, text, sha256_file(path), base)


class DomainRegistry:
    """The domains in force, by task type; a new version replaces them without a restart. Each
    domain is parsed on its task type's first plan (unified-planning's HDDL reader takes about a
    second a domain: a command planning a user's own HDDL, or a worker planning a few task types,
    paid 8 s for all seven), and once per file hash for the process's life."""

    def __init__(self, ontology: Ontology):
        self.ontology = ontology
        self._lock = threading.Lock()  # the version in force, and every parse (one at a time)
        self._cache: dict[str, LoadedDomain] = {}
        self.version: DomainVersion | None = None
        self._files: dict[str, list[tuple[str, Path]]] = {}  # task type -> (cache key, file), in order
        self._by_type: dict[str, list[LoadedDomain]] = {}  # the task types parsed so far
        self._errors: dict[str, str] = {}  # task type -> why its domain could not be loaded
        # the puts the version's demonstrations made beyond the ontology's lists: problems say so
        self.accepts: frozenset[tuple[str, str]] = frozenset()

    def load(self, path: Path | str, parse: bool = False) -> DomainVersion:
        """Put a version in force (its files' hashes verified); its domains parsed first with
        parse (the version in force meanwhile plans on: a running planner's update), else each on
        its task type's first plan. A domain that fails to parse is reported for its task type
        while the others plan. Raises only when the version itself cannot be read."""
        version = resolve(path)
        files: dict[str, list[tuple[str, Path]]] = {}
        for task_type in version.task_types:
            for f in version.domain_files(task_type):
                # resolve() verified the manifest's hashes: use them rather than reading each file again
                key = f"{version.manifest.get('files', {}).get(f.name) or sha256_file(f)}:{task_type}"
                files.setdefault(task_type, []).append((key, f))
        by_type: dict[str, list[LoadedDomain]] = {}
        errors: dict[str, str] = {}
        if parse:
            for task_type, listed in files.items():
                by_type[task_type] = self._parse(task_type, listed, errors)
        with self._lock:
            self.version, self._files, self._by_type, self._errors = version, files, by_type, errors
            self.accepts = version.accepts
        log.info("domains in force", extra={"version": version.version, "task_types": sorted(files)})
        return version

    def _parse(self, task_type: str, listed: list[tuple[str, Path]], errors: dict[str, str]) -> list[LoadedDomain]:
        loaded = []
        for key, f in listed:
            dom = self._cache.get(key)
            if dom is None:
                try:
                    dom = self._cache[key] = parse_domain(f, task_type, self.ontology)
                except DomainError as exc:
                    errors[task_type] = str(exc)
                    log.error("domain not loaded", extra={"task_type": task_type, "error": str(exc)})
                    continue
            loaded.append(dom)
        return loaded

    def _parsed(self, task_type: str) -> list[LoadedDomain]:
        """The task type's domains, parsed now if not yet (under the lock)."""
        if task_type not in self._by_type and task_type in self._files:
            self._by_type[task_type] = self._parse(task_type, self._files[task_type], self._errors)
        return self._by_type.get(task_type, [])

    def for_task(self, task_type: str) -> list[LoadedDomain]:
        with self._lock:
            return list(self._parsed(task_type))

    def check(self) -> dict[str, str]:
        """Parse every domain of the version in force now: task type -> why its domain could not
        be loaded (empty: all load). The planner service runs it before it serves."""
        with self._lock:
            for task_type in self._files:
                self._parsed(task_type)
            return dict(self._errors)

    @property
    def errors(self) -> dict[str, str]:
        """Why each task type's domain could not be loaded, of those parsed so far (check(): all)."""
        with self._lock:
            return dict(self._errors)

    def names(self) -> list[str]:
        """The version's domains: those that parsed of a task type parsed already, every file of
        one not parsed yet."""
        with self._lock:
            names = []
            for task_type, files in self._files.items():
                parsed = self._by_type.get(task_type)
                names += [d.info.name for d in parsed] if parsed is not None else [f.stem for _, f in files]
            return names


def announced_directory(
    directory: str, version: str, manifest_sha256: str, configured: Path, current: str
) -> Path | None:
    """The version directory an announcement asks the planner to load, after checking it: the
    named version of the planner's own store (configured: the store, or a version in it), newer
    than the current one, its manifest matching the announced sha256. None: that version is the
    one loaded already. DomainStoreError says why an announcement is refused."""
    configured = Path(configured).resolve()
    store = configured.parent.parent if (configured / MANIFEST).is_file() else configured
    if not VERSION_NAME.fullmatch(version or ""):
        raise DomainStoreError(f"{version[:40]!r} is not a version name")
    where = Path(directory).resolve()
    if where != store / "versions" / version:
        raise DomainStoreError(f"{directory[:200]} is not version {version} of the store {store}")
    if version == current:
        return None
    if version_number(version) <= version_number(current):
        raise DomainStoreError(f"{version} is not newer than {current}")
    try:
        sha = sha256_file(where / MANIFEST)
    except OSError as exc:
        raise DomainStoreError(f"cannot read the manifest of {version}: {exc}") from None
    if sha != manifest_sha256:
        raise DomainStoreError(f"the manifest of {version} does not match the announced sha256")
    return where
