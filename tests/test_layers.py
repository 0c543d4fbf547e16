"""Packages import downward only: no import cycle between the packages (and top-level modules) of
``chorus``, nor between any two of its modules, counting imports inside functions too."""

from __future__ import annotations

import ast
from collections import defaultdict
from pathlib import Path

SRC = Path(__file__).parents[1] / "src" / "chorus"


def _modules() -> dict[str, Path]:
    out = {}
    for f in SRC.rglob("*.py"):
        parts = f.relative_to(SRC.parent).with_suffix("").parts
        name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        out[name] = f
    return out


def _imports(path: Path) -> set[str]:
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module and node.module.startswith("chorus"):
            found |= {node.module, *(f"{node.module}.{a.name}" for a in node.names)}
        elif isinstance(node, ast.Import):
            found |= {a.name for a in node.names if a.name.startswith("chorus")}
    return found


def _graph(level) -> dict[str, set[str]]:
    mods = _modules()
    edges: dict[str, set[str]] = defaultdict(set)
    for name, path in mods.items():
        for imported in _imports(path):
            target = imported
            while target and target not in mods:
                target = target.rpartition(".")[0]
            if not target or target == name or name.startswith(target + "."):
                continue  # itself, or a package's own __init__ importing its parts
            a, b = level(name), level(target)
            if a != b:
                edges[a].add(b)
    return edges


def _cycle(edges: dict[str, set[str]]) -> list[str] | None:
    state: dict[str, int] = {}

    def visit(node: str, path: list[str]) -> list[str] | None:
        state[node] = 1
        for nxt in sorted(edges.get(node, ())):
            if state.get(nxt) == 1:
                return [*path[path.index(nxt) :], nxt] if nxt in path else [node, nxt]
            if nxt not in state:
                found = visit(nxt, [*path, nxt])
                if found:
                    return found
        state[node] = 2
        return None

    for start in sorted(edges):
        if start not in state:
            found = visit(start, [start])
            if found:
                return found
    return None


def test_no_cycle_between_packages() -> None:
    edges = _graph(lambda m: ".".join(m.split(".")[:2]))
    assert len(edges) > 10  # the scan sees the packages
    assert _cycle(edges) is None, " -> ".join(_cycle(edges) or [])


def test_no_cycle_between_modules() -> None:
    assert _cycle(_graph(lambda m: m)) is None, " -> ".join(_cycle(_graph(lambda m: m)) or [])


def test_the_serving_path_never_imports_the_trainer() -> None:
    edges = _graph(lambda m: ".".join(m.split(".")[:2]))
    for low in ("chorus.policy", "chorus.serving", "chorus.models", "chorus.checkpoint", "chorus.runtime"):
        reach, todo = set(), [low]
        while todo:
            for n in edges.get(todo.pop(), ()):
                if n not in reach:
                    reach.add(n)
                    todo.append(n)
        assert "chorus.training" not in reach, low
        assert "chorus.eval" not in reach and "chorus.baselines" not in reach, low
