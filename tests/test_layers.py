"""The layers of docs/architecture.md, checked from the imports of every module in st3d_plugin/.

The floors come from the doc's ``Floors, from the top: a -> b, c -> ...`` line (parsed here, so the
doc and this test cannot drift; the test fails when the line cannot be read). A module's floor is
the floor of its top-level name: ``st3d_plugin.engine.hooks`` is on ``engine``'s floor, and
``st3d_plugin/run.py`` and a package ``st3d_plugin/run/`` are both ``run``.

Every ``import`` and ``from ... import`` is read with ``ast``: at module level, in class bodies,
under ``if TYPE_CHECKING:`` and inside functions (a lazy import is still a dependency), relative
imports resolved against the importing module. ``from a import b`` is an edge to the module
``a.b`` when that is a module of ours, else to ``a``.

The rule, as tested:

1. **Down only.** A module imports modules on floors below its own, never above
   (docs/architecture.md: "each layer imports only the layers below it").
2. **Within one package, anything** (``engine.trainer`` may import ``engine.hooks``), subject to
   rule 4.
3. **Siblings on one floor stay apart** (``distill`` and ``selftrain``; ``pretrain`` and
   ``integrations``; ``models``, ``data``, ``eval`` and ``sim``): a comma in the Floors line sets
   two layers side by side, neither below the other, so neither may import the other; where one
   layer uses another the doc draws an arrow. The one exception is the **bottom floor** (beams,
   ops, formats, config, identity, resources, batch, errors, fileio, ...): it is the shared
   foundation, and "each idea has one home" means its members use each other (beams reads its
   sensor profiles with config.py's YAML reader, formats uses the numpy box helpers of
   ops/box_np.py as the doc's "departures" list says, everything raises errors.InputError). On
   the bottom floor sibling imports are allowed, provided the packages of that floor import each
   other without a cycle.
4. **No import cycles** between modules, in the graph of *all* imports: those that run when the
   module is imported (module level, class bodies), the type-only ones under
   ``if TYPE_CHECKING:`` and the lazy ones inside functions. A cycle that typing or a lazy
   import hides is still two modules that cannot be understood, tested or moved apart; a lazy
   import is for cost (cli imports torch that way), not for breaking a cycle.
5. **numpy-only floors import no torch**: ``beams``, ``sim``, ``formats`` and
   ``ops/box_np.py`` (docs/architecture.md) import no torch (nor pcdet, spconv, torchvision),
   neither themselves, at any level, nor through the modules of ours that they import at
   module level (their packages' ``__init__`` included).
6. **Every module has a floor**: a new top-level module or package that the Floors line does
   not name fails, named.
7. The root ``st3d_plugin/__init__.py`` runs for every ``import st3d_plugin.x``: it imports
   nothing of ours and no torch.

``KNOWN_VIOLATIONS`` lists the edges of the current tree that break the rule and are being
removed; every other violation fails, with the module, the import and both floors named.
"""
from __future__ import annotations

import ast
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, FrozenSet, Iterator, List, Optional, Set, Tuple

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = "st3d_plugin"
PACKAGE_DIR = ROOT / PACKAGE
ARCHITECTURE = ROOT / "docs" / "architecture.md"

# The numpy-only layers (docs/architecture.md: "beams, sim and formats stay numpy-only";
# "ops/ ... box_np.py (numpy only)"): module names, and all modules under them.
NUMPY_ONLY = ("st3d_plugin.beams", "st3d_plugin.sim", "st3d_plugin.formats",
              "st3d_plugin.ops.box_np")
TORCH_LIKE = frozenset({"torch", "torchvision", "pcdet", "spconv"})

# (importing module, imported module): edges of the current tree that break the rule above and
# are being removed. Each names its issue; delete the entry when the edge is gone (the test
# fails on an entry that no longer occurs, so the list can only shrink).
KNOWN_VIOLATIONS: Dict[Tuple[str, str], str] = {}  # none left; an entry must name the issue


# --------------------------------------------------------------------------- the doc's floors

def parse_floors(text: str) -> List[Tuple[str, ...]]:
    """The floors of the doc's ``Floors, from the top:`` paragraph, top first; a ValueError
    says what could not be read."""
    match = re.search(r"^Floors, from the top:(.*?)(?:\n\s*\n|\Z)", text, re.M | re.S)
    if match is None:
        raise ValueError("no paragraph starting 'Floors, from the top:'")
    body = " ".join(match.group(1).split()).rstrip(".")
    floors = []
    for part in re.split(r"\s*(?:->|→)\s*", body):
        names = tuple(name.strip() for name in part.split(","))
        bad = [name for name in names if not re.fullmatch(r"[a-z_][a-z0-9_]*", name)]
        if bad:
            raise ValueError(f"floor {part!r} holds {bad}, not module names")
        floors.append(names)
    if len(floors) < 2:
        raise ValueError(f"found {len(floors)} floor(s) in {body!r}; expected 'a -> b, c -> ...'")
    seen: Dict[str, int] = {}
    for index, names in enumerate(floors):
        for name in names:
            if name in seen:
                raise ValueError(f"{name!r} is on two floors")
            seen[name] = index
    return floors


def floor_table() -> Tuple[Dict[str, int], List[Tuple[str, ...]]]:
    """``{top-level name: floor index (0 = top)}`` and the floors, from docs/architecture.md."""
    try:
        floors = parse_floors(ARCHITECTURE.read_text(encoding="utf-8"))
    except ValueError as error:
        pytest.fail(f"cannot read the Floors line of {ARCHITECTURE.relative_to(ROOT)}: {error}")
    table = {name: index for index, names in enumerate(floors) for name in names}
    return table, floors


# --------------------------------------------------------------------------- the imports

@dataclass(frozen=True)
class Import:
    source: str          # importing module, dotted
    target: str          # imported module, dotted (ours: resolved to a module of st3d_plugin)
    line: int
    kind: str            # "module" (runs on import), "typing" (TYPE_CHECKING), "deferred"
    text: str            # the statement, for messages

    @property
    def ours(self) -> bool:
        return self.target == PACKAGE or self.target.startswith(PACKAGE + ".")


def module_files() -> Dict[str, Path]:
    """``{dotted module name: file}`` of every module under st3d_plugin/."""
    modules = {}
    for path in sorted(PACKAGE_DIR.rglob("*.py")):
        if "__pycache__" in path.parts:
            continue
        parts = path.relative_to(ROOT).with_suffix("").parts
        if parts[-1] == "__init__":
            parts = parts[:-1]
        modules[".".join(parts)] = path
    return modules


def _is_type_checking(test: ast.expr) -> bool:
    return ((isinstance(test, ast.Name) and test.id == "TYPE_CHECKING")
            or (isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"))


def _longest_module(name: str, modules: Dict[str, Path]) -> str:
    """``name`` itself if it is a module of ours, else its longest prefix that is."""
    parts = name.split(".")
    while parts and ".".join(parts) not in modules:
        parts.pop()
    return ".".join(parts) if parts else name


class _Collector(ast.NodeVisitor):
    def __init__(self, module: str, is_package: bool, modules: Dict[str, Path], source: str):
        self.module, self.is_package, self.modules = module, is_package, modules
        self.source = source
        self.imports: List[Import] = []
        self._functions = 0
        self._typing = 0

    def _kind(self) -> str:
        if self._functions:
            return "deferred"
        return "typing" if self._typing else "module"

    def _add(self, node: ast.stmt, target: str) -> None:
        if target == PACKAGE or target.startswith(PACKAGE + "."):
            target = _longest_module(target, self.modules)
        text = ast.get_source_segment(self.source, node) or ast.dump(node)
        self.imports.append(Import(self.module, target, node.lineno, self._kind(),
                                   " ".join(text.split())))

    def visit_FunctionDef(self, node: ast.AST) -> None:
        self._functions += 1
        self.generic_visit(node)
        self._functions -= 1

    visit_AsyncFunctionDef = visit_FunctionDef
    visit_Lambda = visit_FunctionDef

    def visit_If(self, node: ast.If) -> None:
        if _is_type_checking(node.test):
            self.visit(node.test)
            self._typing += 1
            for child in node.body:
                self.visit(child)
            self._typing -= 1
            for child in node.orelse:
                self.visit(child)
        else:
            self.generic_visit(node)

    def visit_Import(self, node: ast.Import) -> None:
        for alias in node.names:
            self._add(node, alias.name)

    def visit_ImportFrom(self, node: ast.ImportFrom) -> None:
        if node.level:
            package = self.module.split(".") if self.is_package else self.module.split(".")[:-1]
            if node.level - 1 > len(package) - 1:
                pytest.fail(f"{self.module}:{node.lineno}: relative import above {PACKAGE}")
            base = package[:len(package) - (node.level - 1)]
            name = ".".join(base + ([node.module] if node.module else []))
        else:
            name = node.module or ""
        for alias in node.names:
            candidate = f"{name}.{alias.name}"
            self._add(node, candidate if candidate in self.modules else name)


def collect_imports() -> Tuple[Dict[str, Path], List[Import]]:
    modules = module_files()
    imports: List[Import] = []
    for module, path in modules.items():
        source = path.read_text(encoding="utf-8")
        collector = _Collector(module, path.name == "__init__.py", modules, source)
        collector.visit(ast.parse(source, filename=str(path)))
        imports.extend(collector.imports)
    return modules, imports


@pytest.fixture(scope="module")
def tree() -> Tuple[Dict[str, Path], List[Import]]:
    return collect_imports()


def top_name(module: str) -> Optional[str]:
    """``st3d_plugin.engine.hooks`` -> ``engine``; the root package -> None."""
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else None


def _is_known(imp: Import) -> bool:
    return (imp.source, imp.target) in KNOWN_VIOLATIONS


# --------------------------------------------------------------------------- the parser

def test_floors_line_parses_and_rejects_garbage():
    floors = parse_floors("x\n\nFloors, from the top: cli -> run -> a, b ->\nc, d.\n\nlater\n")
    assert floors == [("cli",), ("run",), ("a", "b"), ("c", "d")]
    assert parse_floors("Floors, from the top: a → b, c")[1] == ("b", "c")
    with pytest.raises(ValueError, match="no paragraph"):
        parse_floors("Layers: a -> b")
    with pytest.raises(ValueError, match="not module names"):
        parse_floors("Floors, from the top: a -> b (numpy only) -> c")
    with pytest.raises(ValueError, match="two floors"):
        parse_floors("Floors, from the top: a -> b -> a")
    with pytest.raises(ValueError, match="expected"):
        parse_floors("Floors, from the top: a, b")


def test_doc_floors_line_is_read():
    table, floors = floor_table()
    assert floors[0] == ("cli",), floors
    for name in ("run", "engine", "beams", "errors"):
        assert name in table


def test_collector_resolves_relative_and_nested_imports():
    modules = {"st3d_plugin": Path("a"), "st3d_plugin.engine": Path("b"),
               "st3d_plugin.engine.hooks": Path("c"), "st3d_plugin.engine.trainer": Path("d"),
               "st3d_plugin.errors": Path("e")}
    source = ("from typing import TYPE_CHECKING\n"
              "from . import trainer\n"
              "from ..errors import InputError\n"
              "if TYPE_CHECKING:\n    from .trainer import Trainer\nelse:\n    import torch\n"
              "class A:\n    import numpy\n"
              "def f():\n    from st3d_plugin.engine import hooks, nothing\n")
    collector = _Collector("st3d_plugin.engine.hooks", False, modules, source)
    collector.visit(ast.parse(source))
    found = [(imp.target, imp.kind) for imp in collector.imports]
    assert found == [("typing", "module"), ("st3d_plugin.engine.trainer", "module"),
                     ("st3d_plugin.errors", "module"), ("st3d_plugin.engine.trainer", "typing"),
                     ("torch", "module"), ("numpy", "module"),
                     ("st3d_plugin.engine.hooks", "deferred"), ("st3d_plugin.engine", "deferred")]


# --------------------------------------------------------------------------- the rule

def test_every_module_has_a_floor(tree):
    modules, _ = tree
    table, _ = floor_table()
    missing = sorted({f"{PACKAGE}.{top_name(module)}" for module in modules
                      if top_name(module) is not None and top_name(module) not in table})
    assert not missing, (f"{missing} not on any floor: name them in the 'Floors, from the top' "
                         f"line of docs/architecture.md")


def test_root_package_imports_nothing(tree):
    _, imports = tree
    bad = [f"{imp.text} (line {imp.line})" for imp in imports
           if imp.source == PACKAGE and (imp.ours or imp.target.split(".")[0] in TORCH_LIKE)]
    assert not bad, f"{PACKAGE}/__init__.py runs for every submodule; it imports {bad}"


def layer_violations(imports: List[Import], table: Dict[str, int],
                     floors: List[Tuple[str, ...]]) -> List[str]:
    bottom = len(floors) - 1
    found = []
    for imp in imports:
        source, target = top_name(imp.source), top_name(imp.target)
        if not imp.ours or target is None or source is None or source == target:
            continue
        if source not in table or target not in table:
            continue  # reported by test_every_module_has_a_floor
        if _is_known(imp):
            continue
        mine, theirs = table[source], table[target]
        where = f"{imp.source} (floor {', '.join(floors[mine])}) imports {imp.target}"
        there = f"(floor {', '.join(floors[theirs])})"
        if theirs < mine:
            found.append(f"{where} {there}, a floor above: line {imp.line}: {imp.text}")
        elif theirs == mine and mine != bottom:
            found.append(f"{where} {there}, a sibling on the same floor: line {imp.line}: "
                         f"{imp.text}")
    return found


def test_layers_import_only_floors_below(tree):
    _, imports = tree
    table, floors = floor_table()
    found = layer_violations(imports, table, floors)
    assert not found, "imports against docs/architecture.md's floors:\n" + "\n".join(found)


def test_layer_rule_catches_up_and_sideways_imports():
    table = {"cli": 0, "distill": 1, "selftrain": 1, "engine": 2, "beams": 3, "config": 3}
    floors = [("cli",), ("distill", "selftrain"), ("engine",), ("beams", "config")]
    def imp(source, target):
        return Import(f"st3d_plugin.{source}.m", f"st3d_plugin.{target}.n", 3, "deferred",
                      f"import {target}")
    found = layer_violations([imp("engine", "distill"), imp("distill", "selftrain"),
                              imp("beams", "config"), imp("distill", "engine"),
                              imp("engine", "engine"), imp("cli", "beams")], table, floors)
    assert len(found) == 2
    assert "st3d_plugin.engine.m (floor engine) imports st3d_plugin.distill.n " \
           "(floor distill, selftrain), a floor above" in found[0]
    assert "a sibling on the same floor" in found[1]


def _components(graph: Dict[str, Set[str]]) -> List[List[str]]:
    """The strongly connected components with more than one node, or a self-loop, each sorted
    (Tarjan, iterative)."""
    index: Dict[str, int] = {}
    low: Dict[str, int] = {}
    stack: List[str] = []
    on_stack: Set[str] = set()
    components: List[List[str]] = []
    counter = 0
    for start in sorted(graph):
        if start in index:
            continue
        work = [(start, iter(sorted(graph[start])))]
        index[start] = low[start] = counter
        counter += 1
        stack.append(start)
        on_stack.add(start)
        while work:
            node, children = work[-1]
            for child in children:
                if child not in graph:
                    continue
                if child not in index:
                    index[child] = low[child] = counter
                    counter += 1
                    stack.append(child)
                    on_stack.add(child)
                    work.append((child, iter(sorted(graph[child]))))
                    break
                if child in on_stack:
                    low[node] = min(low[node], index[child])
            else:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[node])
                if low[node] == index[node]:
                    component = []
                    while True:
                        member = stack.pop()
                        on_stack.discard(member)
                        component.append(member)
                        if member == node:
                            break
                    if len(component) > 1 or node in graph[node]:
                        components.append(sorted(component))
    return components


def _cycles(graph: Dict[str, Set[str]]) -> List[List[str]]:
    """One cycle through each strongly connected component."""
    return [_one_cycle(graph, component) for component in _components(graph)]


def _one_cycle(graph: Dict[str, Set[str]], component: List[str]) -> List[str]:
    """A path first -> ... -> first inside one strongly connected component."""
    members, first = set(component), component[0]
    paths = {first: [first]}
    frontier = [first]
    while frontier:
        nxt = []
        for node in frontier:
            for child in sorted(graph[node] & members):
                if child == first:
                    return paths[node] + [first]
                if child not in paths:
                    paths[child] = paths[node] + [child]
                    nxt.append(child)
        frontier = nxt
    return component


def import_graph(imports: List[Import], kinds: FrozenSet[str]) -> Dict[str, Set[str]]:
    graph: Dict[str, Set[str]] = {}
    for imp in imports:
        graph.setdefault(imp.source, set())
        if imp.ours and imp.kind in kinds and not _is_known(imp) and imp.target != imp.source:
            graph[imp.source].add(imp.target)
    return graph


def test_no_import_cycles(tree):
    modules, imports = tree
    graph = import_graph(imports, frozenset({"module", "typing", "deferred"}))
    for module in modules:
        graph.setdefault(module, set())
    components = _components(graph)
    described = []
    for component in components:
        cycle = _one_cycle(graph, component)
        steps = []
        for source, target in zip(cycle, cycle[1:]):
            lines = sorted({f"line {imp.line}" + {"module": "", "typing": " (TYPE_CHECKING)",
                                                  "deferred": " (in a function)"}[imp.kind]
                            for imp in imports if imp.source == source and imp.target == target})
            steps.append(f"{source} -> {target} ({', '.join(lines)})")
        described.append("; ".join(steps) + (f" (all in this tangle: {component})"
                                              if len(component) > len(cycle) - 1 else ""))
    assert not components, "import cycles:\n" + "\n".join(described)


def test_cycle_finder_finds_cycles():
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a", "d"}, "d": set(), "e": {"e"}}
    assert _cycles(graph) == [["a", "b", "c", "a"], ["e", "e"]]
    assert _cycles({"a": {"b"}, "b": set()}) == []
    assert _components({"a": {"b", "c"}, "b": {"a"}, "c": {"a"}}) == [["a", "b", "c"]]


def test_bottom_floor_packages_import_each_other_without_a_cycle(tree):
    _, imports = tree
    table, floors = floor_table()
    bottom = len(floors) - 1
    graph: Dict[str, Set[str]] = {name: set() for name in floors[bottom]}
    for imp in imports:
        source, target = top_name(imp.source), top_name(imp.target)
        if (imp.ours and source in graph and target in graph and source != target
                and not _is_known(imp)):
            graph[source].add(target)
    cycles = _cycles(graph)
    assert not cycles, f"the bottom floor's packages import each other in a cycle: {cycles}"


def _numpy_only(module: str) -> bool:
    return any(module == name or module.startswith(name + ".") for name in NUMPY_ONLY)


def _parents(module: str) -> Iterator[str]:
    parts = module.split(".")
    for end in range(1, len(parts)):
        yield ".".join(parts[:end])


def torch_violations(modules: Dict[str, Path], imports: List[Import]) -> List[str]:
    by_source: Dict[str, List[Import]] = {}
    for imp in imports:
        by_source.setdefault(imp.source, []).append(imp)
    found = []
    for module in sorted(modules):
        if not _numpy_only(module):
            continue
        # Direct, at any level (a lazy torch import still makes the layer need torch).
        for imp in by_source.get(module, []):
            if imp.target.split(".")[0] in TORCH_LIKE:
                found.append(f"{module} line {imp.line}: {imp.text}")
        # Through our modules loaded with it: what it imports at module level, transitively,
        # and the __init__ of every package on the way.
        chain: Dict[str, List[str]] = {module: [module]}
        queue = [module]
        while queue:
            current = queue.pop()
            nexts = [(imp.target, imp.target) for imp in by_source.get(current, [])
                     if imp.ours and imp.kind == "module"]
            nexts += [(parent, f"{parent} (package)") for parent in _parents(current)]
            for target, label in nexts:
                if target in modules and target not in chain:
                    chain[target] = chain[current] + [label]
                    queue.append(target)
        for loaded, path in chain.items():
            if loaded == module:
                continue
            for imp in by_source.get(loaded, []):
                if imp.kind == "module" and imp.target.split(".")[0] in TORCH_LIKE:
                    found.append(f"{module} loads {' -> '.join(path)}, whose line {imp.line} "
                                 f"runs {imp.text}")
    return found


def test_numpy_only_floors_import_no_torch(tree):
    found = torch_violations(*tree)
    assert not found, "numpy-only layers that need torch:\n" + "\n".join(found)


def test_torch_check_follows_module_level_imports_and_packages():
    modules = {name: Path(name) for name in (
        "st3d_plugin", "st3d_plugin.ops", "st3d_plugin.ops.box_np", "st3d_plugin.ops.iou",
        "st3d_plugin.beams", "st3d_plugin.beams.a", "st3d_plugin.beams.b", "st3d_plugin.config")}
    def imp(source, target, kind="module"):
        return Import(source, target, 1, kind, f"import {target}")
    clean = [imp("st3d_plugin.ops.iou", "torch"), imp("st3d_plugin.beams.a", "st3d_plugin.config"),
             imp("st3d_plugin.config", "torch", "deferred")]
    assert torch_violations(modules, clean) == []
    found = torch_violations(modules, clean + [
        imp("st3d_plugin.beams.b", "torch.nn", "deferred"),
        imp("st3d_plugin.ops", "st3d_plugin.ops.iou")])
    assert found == ["st3d_plugin.beams.b line 1: import torch.nn",
                     "st3d_plugin.ops.box_np loads st3d_plugin.ops.box_np -> st3d_plugin.ops "
                     "(package) -> st3d_plugin.ops.iou, whose line 1 runs import torch"]


def test_known_violations_still_occur(tree):
    """An entry of KNOWN_VIOLATIONS whose edge is gone must be deleted, so the list shrinks."""
    _, imports = tree
    edges = {(imp.source, imp.target) for imp in imports}
    gone = sorted(f"{source} -> {target}" for source, target in KNOWN_VIOLATIONS
                  if (source, target) not in edges)
    assert not gone, f"fixed, delete from KNOWN_VIOLATIONS in tests/test_layers.py: {gone}"
