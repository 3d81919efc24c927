"""The project's modules import one another without a circle: no two modules import each other,
directly or through others (an import inside a function or under TYPE_CHECKING counts too)."""

import ast
import os

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def imports_of(source: str, modules: set) -> set:
    """The names in `modules` that `source` imports anywhere (module level, in a function, under
    `if TYPE_CHECKING:`)."""
    found = set()
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            found |= {alias.name.split(".")[0] for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            found.add(node.module.split(".")[0])
    return found & modules


def circles(graph: dict) -> list:
    """The modules of `graph` {module: modules it imports} that reach themselves again."""
    def reachable(start):
        seen, stack = set(), [start]
        while stack:
            for module in graph[stack.pop()]:
                if module not in seen:
                    seen.add(module)
                    stack.append(module)
        return seen
    return sorted(module for module in graph if module in reachable(module))


def test_the_circle_finder_on_hand_made_graphs():
    modules = {"a", "b", "c"}
    graph = {"a": imports_of("import b", modules),
             "b": imports_of("def f():\n    from c import x", modules),
             "c": imports_of("from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n"
                             "    import a.sub", modules)}
    assert graph == {"a": {"b"}, "b": {"c"}, "c": {"a"}}
    assert circles(graph) == ["a", "b", "c"]
    assert circles({"a": {"b"}, "b": {"c"}, "c": set()}) == []


def test_no_two_modules_import_each_other():
    modules = {name[:-3] for name in os.listdir(ROOT) if name.endswith(".py")}
    graph = {}
    for module in modules:
        with open(os.path.join(ROOT, f"{module}.py")) as f:
            graph[module] = imports_of(f.read(), modules) - {module}
    assert {"common", "networks", "harness", "reproduce"} <= modules
    assert "common" in graph["networks"]
    assert circles(graph) == [], {module: sorted(graph[module]) for module in circles(graph)}
