"""The code's layout rules, checked from the source (ast): no import cycle between our modules, the
job engine imports nothing of Celery, the library nothing of the service, and the job record's
field names are spelled in one file (issue 11)."""

from __future__ import annotations

import ast
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
PACKAGES = ("himo_lib", "services")


def _modules() -> dict[str, Path]:
    mods = {}
    for pkg in PACKAGES:
        for p in (ROOT / pkg).rglob("*.py"):
            if "_gen" in p.parts or "__pycache__" in p.parts:
                continue
            name = ".".join(p.relative_to(ROOT).with_suffix("").parts)
            mods[name.removesuffix(".__init__")] = p
    return mods


def _imports(name: str, path: Path, mods: dict[str, Path]) -> set[str]:
    """Our modules that ``name`` imports anywhere in its file (functions included)."""
    def resolve(n: str):
        while n and n not in mods:
            n = n.rpartition(".")[0]
        return n or None

    base = name if path.name == "__init__.py" else name.rpartition(".")[0]
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out |= {r for a in node.names if (r := resolve(a.name))}
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                b = base
                for _ in range(node.level - 1):
                    b = b.rpartition(".")[0]
                full = f"{b}.{node.module}" if node.module else b
            else:
                full = node.module or ""
            out |= {r for a in node.names if (r := resolve(f"{full}.{a.name}") or resolve(full))}
    out.discard(name)
    return out


def _external_imports(path: Path) -> set[str]:
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and not node.level and node.module:
            out.add(node.module.split(".")[0])
    return out


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one module, ignoring a package importing its own
    children (``pkg`` ⇄ ``pkg.sub`` only)."""
    index, low, stack, on, comps, counter = {}, {}, [], set(), [], [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in graph.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                comps.append(sorted(comp))

    for v in list(graph):
        if v not in index:
            visit(v)
    family = lambda a, b: a.startswith(b + ".") or b.startswith(a + ".")  # noqa: E731
    return [c for c in comps if not all(any(family(x, o) for o in c if o != x) for x in c)]


def test_the_cycle_finder_sees_a_cycle():
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert cycles({"p": {"p.x"}, "p.x": {"p"}}) == []  # a package face and its child
    assert cycles({"a": {"b"}, "b": set()}) == []


def test_no_import_cycle_between_our_modules():
    mods = _modules()
    assert "services.jobs.model" in mods and "himo_lib.pipeline" in mods
    graph = {m: _imports(m, p, mods) for m, p in mods.items()}
    assert cycles(graph) == []


def test_the_job_engine_imports_nothing_of_celery_and_the_library_nothing_of_the_service():
    """Also: the estimators do not import the compensation step (ego motion: himo_lib.motion)."""
    mods = _modules()
    for name, path in mods.items():
        ext = _external_imports(path)
        if name.startswith("services.jobs"):
            assert not ext & {"celery", "kombu"}, f"{name} imports {ext & {'celery', 'kombu'}}"
            assert not any(m.startswith("services.worker") for m in _imports(name, path, mods)), name
        if name.startswith("himo_lib"):
            assert not any(m.startswith("services") for m in _imports(name, path, mods)), name
        if name.startswith("himo_lib.estimators"):  # ego motion is himo_lib.motion, not the compensation step
            assert "himo_lib.compensation" not in _imports(name, path, mods), name


#: the job hash's per-item field names (services.jobs.model.Fields)
_FIELD = re.compile(r"^(item_(progress|size|result|report|done|error|autolabel|timing)|attempts|stage_done|"
                    r"lease_token):")


def _string_parts(tree: ast.AST):
    for node in ast.walk(tree):
        if isinstance(node, ast.Constant) and isinstance(node.value, str):
            yield node.lineno, node.value
        elif isinstance(node, ast.JoinedStr):  # f"item_result:{i}": its first literal part
            first = node.values[0] if node.values else None
            if isinstance(first, ast.Constant) and isinstance(first.value, str):
                yield node.lineno, first.value


def test_job_field_names_are_spelled_only_in_the_job_model():
    found = []
    for path in [*(ROOT / "services").rglob("*.py"), *(ROOT / "benchmarks").rglob("*.py")]:
        if path == ROOT / "services" / "jobs" / "model.py":
            continue
        for line, text in _string_parts(ast.parse(path.read_text())):
            if _FIELD.match(text):
                found.append(f"{path.relative_to(ROOT)}:{line}: {text!r}")
    assert not found, "job field names outside services/jobs/model.py (use Fields):\n" + "\n".join(found)
    model = (ROOT / "services" / "jobs" / "model.py").read_text()
    assert sum(1 for _, t in _string_parts(ast.parse(model)) if _FIELD.match(t)) >= 10
