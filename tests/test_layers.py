"""The layers hold: each import is read from the source (ast), so a violation names its file and line.

Top to bottom: the CLI; commands (`app/commands/`, `calibration/`) and benches (`app/benches/`); the
runtime (`app/runtime/`, the conductor) over the servo core (`app/servo/`); policy, control, metrics,
logging, remote and config; drivers (`drivers/`), which use nothing of the app. Function-level imports
count: a lazy import is still a dependency.
"""

from __future__ import annotations

import ast
from dataclasses import dataclass
from pathlib import Path

import pytest

from app.config import REPO_ROOT

PACKAGES = ("app", "drivers", "calibration", "tasks", "plugins")
BELOW_RUNTIME = ("app.config", "app.errors", "app.argtypes", "app.control", "app.policy", "app.logging",
                 "app.metrics", "app.remote")  # fmt: skip
ABOVE_RUNTIME = ("app.cli", "app.commands", "app.benches", "calibration", "tasks", "plugins")


@dataclass(frozen=True)
class Import:
    source: str  # the importing module
    path: Path
    line: int
    target: str  # the imported module

    def __str__(self) -> str:
        return f"{self.path.relative_to(REPO_ROOT)}:{self.line}: {self.source} imports {self.target}"


def module_name(path: Path) -> str:
    rel = path.relative_to(REPO_ROOT)
    if rel.parts[0] == "plugins":  # plugins/<dist>/<package>/...: the package is what Python imports
        rel = Path(*rel.parts[2:])
    parts = list(rel.with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def imports_of(path: Path, text: str | None = None) -> list[Import]:
    """The project's modules that ``path`` (or ``text``, read as that file) imports."""
    source = module_name(path)
    package = source if path.name == "__init__.py" else source.rpartition(".")[0]
    found = []
    for node in ast.walk(ast.parse(path.read_text() if text is None else text, str(path))):
        if isinstance(node, ast.Import):
            found += [Import(source, path, node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join([*anchor, base] if base else anchor)
            # `from pkg import mod` imports the module pkg.mod where there is one
            for alias in node.names:
                target = f"{base}.{alias.name}"
                found.append(Import(source, path, node.lineno, target if _is_module(target) else base))
    return [imp for imp in found if imp.target.split(".")[0] in PACKAGES + _plugin_packages()]


def _is_module(name: str) -> bool:
    rel = Path(*name.split("."))
    roots = [REPO_ROOT] + [p for p in (REPO_ROOT / "plugins").iterdir() if p.is_dir()]
    return any((root / rel).with_suffix(".py").is_file() or (root / rel / "__init__.py").is_file() for root in roots)


def project_imports(roots=PACKAGES, base: Path = REPO_ROOT) -> list[Import]:
    found = []
    for root in roots:
        for path in sorted((base / root).rglob("*.py")):
            if "_pb2" in path.name or ".egg-info" in str(path):
                continue
            found += imports_of(path)
    return found


def _plugin_packages() -> tuple[str, ...]:
    return tuple(p.name for p in (REPO_ROOT / "plugins").glob("*/*") if (p / "__init__.py").is_file())


def within(module: str, prefixes) -> bool:
    return any(
        module == p or module.startswith(p + ".") for p in ((prefixes,) if isinstance(prefixes, str) else prefixes)
    )


def violations(found: list[Import]) -> list[str]:
    bad = []
    for imp in found:
        src, dst = imp.source, imp.target
        if within(src, "drivers") and not within(dst, "drivers"):
            bad.append(f"{imp}: drivers use nothing of the app")
        elif within(src, BELOW_RUNTIME) and within(dst, ("app.runtime", "app.servo", *ABOVE_RUNTIME)):
            bad.append(f"{imp}: policy, control, metrics, logging, remote and config sit below the runtime")
        elif within(src, "app.servo") and within(dst, ("app.runtime", *ABOVE_RUNTIME)):
            bad.append(f"{imp}: the servo core sits below the conductor and imports no command or bench")
        elif within(src, "app.runtime") and within(dst, ABOVE_RUNTIME):
            bad.append(f"{imp}: the runtime imports no command and no bench")
        elif within(dst, "app.benches") and not within(src, ("app.cli", "app.benches")):
            bad.append(f"{imp}: benches are imported only by the CLI")
        elif (
            within(dst, "app.commands")
            and not within(src, ("app.cli", "app.commands", "app.benches"))
            and not (within(src, "calibration") and dst == "app.commands.console")
        ):
            bad.append(f"{imp}: commands are imported only by the CLI (calibration may use the operator console)")
        elif (
            within(src, ("calibration", *_plugin_packages()))
            and within(dst, ("app.runtime", "app.servo"))
            and dst != "app.runtime"
        ):
            bad.append(f"{imp}: use the runtime's public entry points (`from app.runtime import ...`)")
    return bad


def cycles(found: list[Import]) -> list[list[str]]:
    graph: dict[str, set[str]] = {}
    for imp in found:
        if imp.source != imp.target:
            graph.setdefault(imp.source, set()).add(imp.target)
    index, low, stack, on_stack, result, counter = {}, {}, [], set(), [], [0]

    def visit(node: str) -> None:  # Tarjan's strongly connected components
        index[node] = low[node] = counter[0]
        counter[0] += 1
        stack.append(node)
        on_stack.add(node)
        for nxt in sorted(graph.get(node, ())):
            if nxt not in index:
                visit(nxt)
                low[node] = min(low[node], low[nxt])
            elif nxt in on_stack:
                low[node] = min(low[node], index[nxt])
        if low[node] == index[node]:
            component = []
            while True:
                member = stack.pop()
                on_stack.discard(member)
                component.append(member)
                if member == node:
                    break
            if len(component) > 1:
                result.append(sorted(component))

    for node in sorted(graph):
        if node not in index:
            visit(node)
    return result


def test_every_import_keeps_to_its_layer():
    bad = violations(project_imports())
    assert not bad, "layer violations:\n" + "\n".join(bad)


def test_no_import_circles():
    found = cycles(project_imports())
    assert not found, "import circles: " + "; ".join(" <-> ".join(c) for c in found)


@pytest.mark.parametrize(
    ("added", "expected"),
    [
        (
            "from app import config\n",
            "drivers/dobot/arm.py:1: drivers.dobot.arm imports app.config: drivers use nothing",
        ),
        ("from app.benches import faults\n", "arm.py:1: drivers.dobot.arm imports app.benches.faults: drivers use"),
    ],
)
def test_a_driver_importing_the_app_is_named_by_file_and_line(added, expected):
    """The same file with one line added at its top fails, and the message names the file and line."""
    path = REPO_ROOT / "drivers" / "dobot" / "arm.py"
    assert not violations(imports_of(path))
    found = violations(imports_of(path, added + path.read_text()))
    assert any(expected in v for v in found), found


def test_an_import_circle_is_found():
    a = Import("app.x", REPO_ROOT / "app" / "x.py", 1, "app.y")
    b = Import("app.y", REPO_ROOT / "app" / "y.py", 3, "app.x")
    assert cycles([a, b]) == [["app.x", "app.y"]]
