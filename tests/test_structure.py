"""The package's structure: every import arrow points down (no circle, module-level or lazy),
read from the source as Python reads it."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).parent.parent
PACKAGE = ROOT / "evalharness"


def import_graph(package: Path = PACKAGE) -> dict[str, set[str]]:
    """module -> the package's modules it imports (at any depth of its code: a lazy import in
    a function body is a dependency too)."""
    modules = {}
    for path in package.rglob("*.py"):
        parts = list(path.relative_to(package.parent).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        modules[".".join(parts)] = path

    def resolve(name: str) -> str | None:
        while name and name not in modules:
            name = name.rpartition(".")[0]
        return name or None

    graph: dict[str, set[str]] = {name: set() for name in modules}
    for name, path in modules.items():
        here = name.split(".") if path.name == "__init__.py" else name.split(".")[:-1]
        for node in ast.walk(ast.parse(path.read_text())):
            targets = []
            if isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    anchor = here[: len(here) - (node.level - 1)]
                    base = ".".join([*anchor, *([base] if base else [])])
                targets = [
                    f"{base}.{a.name}" if f"{base}.{a.name}" in modules else base
                    for a in node.names
                ]
            elif isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            for target in targets:
                found = resolve(target) if target.startswith("evalharness") else None
                if found is not None and found != name:
                    graph[name].add(found)
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def test_the_cycle_finder_finds_a_planted_cycle(tmp_path):
    root = tmp_path / "evalharness"
    (root / "sub").mkdir(parents=True)
    (root / "__init__.py").write_text("")
    (root / "sub" / "__init__.py").write_text("")
    (root / "a.py").write_text("def f():\n    from evalharness.sub import b\n")
    (root / "sub" / "b.py").write_text("from ..a import f\n")
    (root / "c.py").write_text("import evalharness.a\n")
    graph = import_graph(root)
    assert graph["evalharness.c"] == {"evalharness.a"}
    assert cycles(graph) == [["evalharness.a", "evalharness.sub.b"]]


def test_no_import_circle_in_the_package():
    graph = import_graph()
    assert len(graph) > 60 and "evalharness.runner" in graph["evalharness.cli.run"]
    assert cycles(graph) == []


class CountingRegistry(dict):
    """The suite registry, counting the questions asked of it."""

    asked = 0

    def get(self, key, default=None):
        type(self).asked += 1
        return super().get(key, default)

    def __getitem__(self, key):
        type(self).asked += 1
        return super().__getitem__(key)


def test_a_run_asks_the_suite_registry_once(tmp_path, monkeypatch):
    """The suite is resolved once, at the command line, and handed to the runner and the
    executors (which used to ask the registry the same question five times)."""
    from evalharness import suites
    from evalharness.cli import cli, run_guarded
    from evalharness.record.reader import read_run

    monkeypatch.setattr(suites, "ADAPTERS", CountingRegistry(suites.ADAPTERS))
    CountingRegistry.asked = 0
    out = tmp_path / "once.mcap"
    args = ["run", "--policy", "plugin:oracle", "--suite", "smoke", "--tasks", "reach-v3",
            "--episodes", "1", "--trials", "1", "--workers", "1", "--quiet", "-o", str(out)]  # fmt: skip
    assert run_guarded(cli, args, "evalharness") == 0
    assert len(read_run(out).trials) == 1
    assert CountingRegistry.asked == 1


def test_every_subpackage_is_in_the_wheel():
    """pyproject lists the packages explicitly: a new subpackage left out would be missing
    from an installed wheel (an editable install hides it)."""
    import tomllib

    listed = set(
        tomllib.loads((PACKAGE.parent / "pyproject.toml").read_text())["tool"]["setuptools"][
            "packages"
        ]
    )
    found = {
        ".".join(p.parent.relative_to(PACKAGE.parent).parts) for p in PACKAGE.rglob("__init__.py")
    }
    assert found - listed == set()


def test_the_readmes_nox_sessions_and_the_mutation_config_exist():
    """Every `nox -s NAME` the README names is a session of noxfile.py, and the mutation run's
    modules and tests ([tool.mutmut]) are files of this tree."""
    import fnmatch
    import re
    import tomllib

    readme = (ROOT / "README.md").read_text()
    named = {s for line in re.findall(r"nox -s ([\w ]+)", readme) for s in line.split()}
    sessions = set(re.findall(r"@nox\.session\ndef (\w+)", (ROOT / "noxfile.py").read_text()))
    assert {"mutants", "tests", "bench"} <= named and named <= sessions, named - sessions
    config = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["mutmut"]
    files = [str(p.relative_to(ROOT)) for p in (ROOT / "evalharness").rglob("*.py")]
    for pattern in config["only_mutate"]:
        assert fnmatch.filter(files, pattern), pattern
    for test in config["pytest_add_cli_args_test_selection"]:
        assert (ROOT / test).is_file(), test
