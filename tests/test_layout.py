"""The dependency rule, read off the imports of every module under services/ (the `htnlift`
package): nothing imports upward, and there are no cycles between packages.

- `common` (the shared core) imports only itself;
- `sim` (the world) imports only the core;
- a service (llm, vision, planner, controller, learner) imports the core, itself, and the other
  services' `client` modules; the controller also drives the simulator, its default agent;
- `stack` (router, supervisor) imports only the core;
- `evaluation` may import anything, and only the CLI imports it."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

from htnlift.common.source_digest import import_statements

SOURCE = Path(__file__).resolve().parents[1] / "services"
PACKAGE = "htnlift"
SERVICES = ("llm", "vision", "planner", "controller", "learner")


def module_of(path: Path, root: Path) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join([PACKAGE, *parts])


def imports_of(path: Path, root: Path) -> set[str]:
    """Absolute names of the project modules a file imports (at any depth, function-level too)."""
    out: set[str] = set()
    for base, names, from_package in import_statements(path, module_of(path, root)):
        if base == PACKAGE:
            continue
        # `from pkg import submodule` names the submodule
        out |= {f"{base}.{n}" for n in names} if names and (from_package or base.count(".") < 2) else {base}
    return out


def layer_of(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else ""


def violations(root: Path) -> list[str]:
    bad = []
    for path in sorted(root.rglob("*.py")):
        if "pb" in path.relative_to(root).parts:
            continue
        mod = module_of(path, root)
        here = layer_of(mod)
        for dep in sorted(imports_of(path, root)):
            there = layer_of(dep)
            if there == here or there == "common":
                continue
            if here == "cli":
                continue
            if there == "evaluation":
                bad.append(f"{mod} imports {dep}: only the CLI imports the evaluation package")
            elif here == "evaluation":
                continue
            elif here in ("common", "sim", "stack"):
                bad.append(f"{mod} imports {dep}: {here} imports only the shared core")
            elif here in SERVICES:
                if there in SERVICES and dep.split(".")[2:3] == ["client"]:
                    continue
                if here == "controller" and there == "sim":
                    continue
                bad.append(f"{mod} imports {dep}: a service imports only the core and other services' clients")
            else:
                bad.append(f"{mod} imports {dep}: {here or 'the package root'} is outside the layout")
    return bad


def package_cycles(root: Path) -> list[list[str]]:
    graph: dict[str, set[str]] = {}
    for path in root.rglob("*.py"):
        if "pb" in path.relative_to(root).parts:
            continue
        here = layer_of(module_of(path, root))
        graph.setdefault(here, set()).update(layer_of(d) for d in imports_of(path, root) if layer_of(d) != here)
    cycles, state = [], {}

    def visit(node: str, trail: list[str]) -> None:
        state[node] = "open"
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == "open":
                cycles.append(trail[trail.index(nxt) :] + [nxt] if nxt in trail else [node, nxt])
            elif nxt not in state:
                visit(nxt, trail + [nxt])
        state[node] = "done"

    for n in sorted(graph):
        if n not in state:
            visit(n, [n])
    return cycles


def test_no_import_runs_upward():
    assert violations(SOURCE) == []


def test_no_cycles_between_packages():
    assert package_cycles(SOURCE) == []


def test_the_rule_catches_an_upward_import(tmp_path):
    """The check fails on a tree like the one before the redesign: the simulator inside the
    controller, imported by the planner's evaluation and by vision."""
    for name, text in {
        "common/__init__.py": "",
        "common/grid.py": "",
        "controller/__init__.py": "",
        "controller/sim/__init__.py": "",
        "controller/sim/world.py": "",
        "controller/policy/navigation.py": "from ...common.grid import X\n",
        "planner/__init__.py": "",
        "planner/evaluate.py": "from ..controller.sim.world import World\n",
        "vision/__init__.py": "",
        "vision/mapping.py": "from ..controller.policy.navigation import GridFrame\n",
        "controller/runtime.py": "from ..vision.mapping import SemanticMap\n",
    }.items():
        (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / name).write_text(text)
    found = violations(tmp_path)
    assert any("planner.evaluate imports htnlift.controller.sim.world" in v for v in found)
    assert any("vision.mapping imports htnlift.controller.policy.navigation" in v for v in found)
    assert any("controller.runtime imports htnlift.vision.mapping" in v for v in found)
    assert ["controller", "vision", "controller"] in package_cycles(tmp_path) or [
        "vision",
        "controller",
        "vision",
    ] in package_cycles(tmp_path)


@pytest.mark.parametrize("package", ["common", "sim", "evaluation", "stack", *SERVICES])
def test_each_package_says_what_it_is_and_may_import(package):
    doc = ast.get_docstring(ast.parse((SOURCE / package / "__init__.py").read_text())) or ""
    assert doc and "import" in doc, f"services/{package}/__init__.py needs a docstring naming what it may import"


MAX_FUNCTION_LINES = 100  # issue 39: a function a reader can hold at once
MAX_CLI_LINES = 150  # cli.py dispatches; each package's commands.py adds its own subcommands


def long_functions(root: Path, limit: int) -> list[str]:
    """Every function (methods and nested ones too) under root longer than limit lines."""
    found = []
    for path in sorted(root.rglob("*.py")):
        if "pb" in path.relative_to(root).parts:  # generated protobuf stubs
            continue
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                length = node.end_lineno - node.lineno + 1
                if length > limit:
                    found.append(f"{path.relative_to(root)}:{node.lineno} {node.name} ({length} lines)")
    return found


def test_no_function_is_longer_than_a_screenful_and_the_cli_only_dispatches():
    assert long_functions(SOURCE, MAX_FUNCTION_LINES) == []
    assert len((SOURCE / "cli.py").read_text().splitlines()) <= MAX_CLI_LINES


def test_the_length_rule_catches_a_long_function(tmp_path):
    (tmp_path / "long.py").write_text("def f():\n" + "    x = 1\n" * MAX_FUNCTION_LINES)
    (tmp_path / "short.py").write_text("def g():\n    return 1\n")
    assert long_functions(tmp_path, MAX_FUNCTION_LINES) == [f"long.py:1 f ({MAX_FUNCTION_LINES + 1} lines)"]
