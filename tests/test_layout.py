"""The source layout of issue #18: no module over ~500 lines and no import cycles.

Both are read from the source files (``ast``, no imports), so the checks take milliseconds. An
import inside a function (deferred on purpose, see README "Source layout") or under
``if TYPE_CHECKING:`` is not an import-time edge; everything else at a module's top level
(including ``try``/``if`` blocks) is.
"""

import ast

from helpers import SRC

#: The most lines a module may have ("~500": a docstring-heavy module may go a little over).
MAX_LINES = 520
#: Modules still over the limit, each being split by its own change (issue #18); remove an entry
#: when its module is split.
OVER_LIMIT: set = set()


def _modules() -> dict:
    """``{dotted name: path}`` of every module of the package."""
    out = {}
    for p in SRC.rglob("*.py"):
        parts = list(p.relative_to(SRC.parent).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = p
    return out


def _top_level_imports(body) -> list:
    out = []
    for n in body:
        if isinstance(n, (ast.Import, ast.ImportFrom)):
            out.append(n)
        elif isinstance(n, ast.If):
            t = n.test
            if getattr(t, "id", None) == "TYPE_CHECKING" or getattr(t, "attr", None) == \
                    "TYPE_CHECKING":
                continue
            out += _top_level_imports(n.body) + _top_level_imports(n.orelse)
        elif isinstance(n, ast.Try):
            out += _top_level_imports(n.body + n.orelse + n.finalbody)
            for h in n.handlers:
                out += _top_level_imports(h.body)
    return out


def import_graph(mods: dict) -> dict:
    """``{module: set of jaxleaf modules it imports when it is imported}``."""
    graph = {}
    for name, path in mods.items():
        pkg = name if path.name == "__init__.py" else name.rpartition(".")[0]
        deps = set()
        for n in _top_level_imports(ast.parse(path.read_text()).body):
            if isinstance(n, ast.Import):
                deps |= {a.name for a in n.names if a.name in mods}
                continue
            if n.level:
                base = pkg.split(".")[: len(pkg.split(".")) - (n.level - 1)]
                target = ".".join(base + ([n.module] if n.module else []))
            else:
                target = n.module
            for a in n.names:
                sub = f"{target}.{a.name}"
                if sub in mods:
                    deps.add(sub)
                elif target in mods:
                    deps.add(target)
        graph[name] = deps
    return graph


def find_cycle(graph: dict) -> list | None:
    """One import cycle ``[a, b, ..., a]`` of ``graph``, or ``None``."""
    state, stack = {}, []

    def visit(u):
        state[u] = "open"
        stack.append(u)
        for v in sorted(graph.get(u, ())):
            if state.get(v) == "open":
                return stack[stack.index(v):] + [v]
            if v not in state and (c := visit(v)):
                return c
        stack.pop()
        state[u] = "done"
        return None

    for m in sorted(graph):
        if m not in state and (c := visit(m)):
            return c
    return None


def test_no_import_cycles():
    mods = _modules()
    graph = import_graph(mods)
    assert "jaxleaf.scene.build" in graph["jaxleaf.scene.scene"]  # the graph sees imports
    assert find_cycle(graph) is None, " -> ".join(find_cycle(graph))


def test_find_cycle_finds_one():
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": set(), "c": {"a", "b"}}) is None


def test_no_module_over_the_line_limit():
    sizes = {p.relative_to(SRC).as_posix(): len(p.read_text().splitlines())
             for p in _modules().values()}
    over = {k: n for k, n in sizes.items() if n > MAX_LINES and k not in OVER_LIMIT}
    assert not over, f"modules over {MAX_LINES} lines (split them along their seams): {over}"
    assert all(k in sizes for k in OVER_LIMIT), "OVER_LIMIT names a module that does not exist"
