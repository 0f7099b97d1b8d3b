"""The import direction of docs/architecture.md: the maths imports no Lightning, no simulator and no data layer."""

from __future__ import annotations

import ast
import builtins
import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "src" / "scvc_lightning"
MATHS = ("batch_keys", "blocks", "edm", "preconditioning", "consistency", "latents", "sampling", "metric_keys", "metrics",
         "stats", "cameras", "seeding")
# what a maths module may import from the package besides the maths: the Denoiser protocol (sampling types with it)
# and the package's base exception, a module that imports nothing
ALLOWED_OUTSIDE_MATHS = ("scvc_lightning.denoisers.base", "scvc_lightning.errors")
HEAVY = ("lightning", "pytorch_lightning", "robosuite", "mujoco")


def package_imports(path: Path) -> list[str]:
    """Every absolute ``scvc_lightning...`` module a file imports, at any depth (lazy imports included)."""
    found = []
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            found += [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            # `from scvc_lightning import edm` imports the module scvc_lightning.edm
            found += ([f"{node.module}.{a.name}" for a in node.names] if node.module == "scvc_lightning"
                      else [node.module])
        elif isinstance(node, ast.ImportFrom) and node.level:
            raise AssertionError(f"{path}: relative import; the package uses absolute imports")
    return [m for m in found if m == "scvc_lightning" or m.startswith("scvc_lightning.")]


def is_allowed(module: str) -> bool:
    parts = module.split(".")
    return (len(parts) == 2 and parts[1] in MATHS) or module in ALLOWED_OUTSIDE_MATHS


def test_the_maths_list_is_the_documented_one():
    doc = (PACKAGE.parents[1] / "docs" / "architecture.md").read_text()
    maths_row = next(line for line in doc.splitlines() if line.startswith("| maths |"))
    assert {m[:-3] for m in maths_row.split("|")[2].replace("`", "").replace(",", " ").split()} == set(MATHS)
    assert all((PACKAGE / f"{m}.py").is_file() for m in MATHS)


@pytest.mark.parametrize("name", MATHS)
def test_maths_module_imports_only_the_maths(name):
    imports = package_imports(PACKAGE / f"{name}.py")
    bad = [m for m in imports if not is_allowed(m)]
    assert not bad, f"scvc_lightning.{name} imports {bad}; the maths may import only {MATHS} and " \
                    f"{ALLOWED_OUTSIDE_MATHS} (docs/architecture.md)"


def test_the_static_check_sees_a_violation(tmp_path):
    bad = tmp_path / "bad.py"
    bad.write_text("from scvc_lightning import edm\n\ndef f():\n    from scvc_lightning.data import schema\n"
                   "    import scvc_lightning.sim.env\n")
    imports = package_imports(bad)
    assert imports == ["scvc_lightning.edm", "scvc_lightning.data", "scvc_lightning.sim.env"]
    assert [m for m in imports if not is_allowed(m)] == ["scvc_lightning.data", "scvc_lightning.sim.env"]


PROBE = """
import importlib, json, sys
importlib.import_module(sys.argv[1])
heavy = sys.argv[2].split(",")
print(json.dumps(sorted(n for n in sys.modules if any(n == h or n.startswith(h + ".") for h in heavy))))
"""


def loaded_heavy(module: str) -> list[str]:
    """The heavy modules that importing ``module`` in a fresh interpreter loads."""
    out = subprocess.run([sys.executable, "-c", PROBE, module, ",".join(HEAVY)], capture_output=True, text=True,
                         check=True)
    return json.loads(out.stdout)


@pytest.mark.parametrize("name", MATHS)
def test_importing_a_maths_module_loads_no_lightning_and_no_simulator(name):
    assert loaded_heavy(f"scvc_lightning.{name}") == []


def test_the_import_probe_sees_lightning():
    assert "lightning" in loaded_heavy("scvc_lightning.module")


# ----------------------------------------------------------------------------------------------------------------
# Whole-package rules, read from the source (AST) so that they hold whatever extras are installed:
# no import cycle, no private name across modules, no print in a library module, no unrestricted unpickling, and
# every exception class of the package under scvc_lightning.errors.SCVCError.

SRC = PACKAGE.parent


def module_of(path: Path, root: Path = SRC) -> str:
    """``scvc_lightning.data.shards`` for ``src/scvc_lightning/data/shards.py``; a package is its ``__init__``."""
    parts = list(path.relative_to(root).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def source_files(root: Path = SRC, package: str = "scvc_lightning") -> dict[str, Path]:
    """Every module of ``package`` under ``root``: module name -> file."""
    return {module_of(p, root): p for p in sorted((root / package).rglob("*.py"))}


class Source:
    """One parsed module: its tree, lines and the package modules its names are bound to."""

    def __init__(self, name: str, path: Path, modules: dict[str, Path], root: Path = SRC) -> None:
        self.name, self.path, self.modules, self.root = name, path, modules, root
        self.text = path.read_text()
        self.lines = self.text.splitlines()
        self.tree = ast.parse(self.text, filename=str(path))
        self.is_package = path.name == "__init__.py"
        self.package = name if self.is_package else name.rpartition(".")[0]

    def where(self, node: ast.AST) -> str:
        return f"{self.path.relative_to(self.root.parent)}:{node.lineno}"

    def absolute(self, node: ast.ImportFrom) -> str:
        """The module an ``from ... import`` names, relative imports resolved against this module's package."""
        if not node.level:
            return node.module or ""
        base = self.package.split(".")
        base = base[:len(base) - node.level + 1]
        return ".".join(base + ([node.module] if node.module else []))

    def bindings(self) -> dict[str, str]:
        """Local name -> the dotted name it is bound to by an import, anywhere in the file (``np`` -> ``numpy``,
        ``load`` -> ``torch.load``, ``m`` -> ``scvc_lightning.a``); ``import a.b`` binds ``a``."""
        bound: dict[str, str] = {}
        for node in ast.walk(self.tree):
            if isinstance(node, ast.Import):
                for a in node.names:
                    bound[a.asname or a.name.split(".")[0]] = a.name if a.asname else a.name.split(".")[0]
            elif isinstance(node, ast.ImportFrom):
                base = self.absolute(node)
                for a in node.names:
                    if a.name != "*":
                        bound[a.asname or a.name] = f"{base}.{a.name}"
        return bound

    def dotted(self, node: ast.AST, bound: dict[str, str]) -> str | None:
        """``np.load`` -> ``numpy.load`` through :meth:`bindings`; None for anything but a dotted name."""
        attrs = []
        while isinstance(node, ast.Attribute):
            attrs.append(node.attr)
            node = node.value
        if not isinstance(node, ast.Name):
            return None
        return ".".join([bound.get(node.id, node.id), *reversed(attrs)])


def walk_runtime(node: ast.AST, skip_main: bool = False):
    """``ast.walk`` without the bodies of ``if TYPE_CHECKING:`` (never executed) and, with ``skip_main``, of
    ``if __name__ == "__main__":`` (a script's own entry point, which may print)."""
    stack = [node]
    while stack:
        node = stack.pop()
        yield node
        children = list(ast.iter_child_nodes(node))
        if isinstance(node, ast.If) and (is_type_checking(node.test) or (skip_main and is_main_guard(node.test))):
            children = [*node.orelse]
        stack.extend(reversed(children))


def is_type_checking(test: ast.AST) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


def is_main_guard(test: ast.AST) -> bool:
    return (isinstance(test, ast.Compare) and isinstance(test.left, ast.Name) and test.left.id == "__name__"
            and len(test.comparators) == 1 and isinstance(test.comparators[0], ast.Constant)
            and test.comparators[0].value == "__main__")


def parse_package(root: Path = SRC) -> dict[str, Source]:
    modules = source_files(root)
    return {name: Source(name, path, modules, root) for name, path in modules.items()}


# -- imports as arrows


def import_arrows(src: Source) -> list[tuple[str, str]]:
    """(imported package module, file:line) for every import the module can execute, at module level or inside a
    function (``if TYPE_CHECKING:`` blocks do not run and do not count).

    ``from scvc_lightning.pkg import name`` is an arrow to ``pkg.name`` when that is a module, else to ``pkg``
    (its ``__init__``). A module that calls ``importlib.import_module`` imports every package module that a string
    literal of it names (the ``scvc`` dispatch tables, the lazy ``__getattr__`` export tables), and a package
    ``__init__`` with a ``__getattr__`` imports the modules that the string values of its dict literals name,
    relative to the package as well: the arrows its lazy table resolves to are the package's imports.
    """
    modules, arrows = src.modules, []

    def add(target: str, node: ast.AST) -> None:
        if target in modules and target != src.name:
            arrows.append((target, src.where(node)))

    calls_import_module = False
    for node in walk_runtime(src.tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                add(a.name, node)
        elif isinstance(node, ast.ImportFrom):
            base = src.absolute(node)
            for a in node.names:
                add(f"{base}.{a.name}" if f"{base}.{a.name}" in modules else base, node)
        elif isinstance(node, ast.Call):
            func = node.func
            calls_import_module |= (isinstance(func, ast.Attribute) and func.attr == "import_module") or (
                isinstance(func, ast.Name) and func.id == "import_module")
    if calls_import_module:
        for node in walk_runtime(src.tree):
            if isinstance(node, ast.Constant) and isinstance(node.value, str):
                add(node.value, node)
    lazy_package = src.is_package and any(isinstance(n, ast.FunctionDef) and n.name == "__getattr__"
                                          for n in src.tree.body)
    if lazy_package:
        for node in src.tree.body:
            value = node.value if isinstance(node, (ast.Assign, ast.AnnAssign)) else None
            if isinstance(value, ast.Dict):
                for v in value.values:
                    if isinstance(v, ast.Constant) and isinstance(v.value, str):
                        add(v.value if v.value in modules else f"{src.name}.{v.value}", v)
    return arrows


def import_graph(sources: dict[str, Source]) -> dict[str, dict[str, str]]:
    """module -> {imported module: file:line of the first such import}."""
    graph: dict[str, dict[str, str]] = {}
    for name, src in sources.items():
        graph[name] = {}
        for target, where in import_arrows(src):
            graph[name].setdefault(target, where)
    return graph


def strongly_connected(graph: dict[str, dict[str, str]]) -> list[list[str]]:
    """Tarjan's strongly connected components with more than one module (a cycle runs through each)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def visit(v: str) -> None:  # iterative, so that a deep graph cannot hit the recursion limit
        work = [(v, iter(sorted(graph[v])))]
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        while work:
            node, children = work[-1]
            child = next(children, None)
            if child is None:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[node])
                if low[node] == index[node]:
                    component = []
                    while True:
                        w = stack.pop()
                        on_stack.discard(w)
                        component.append(w)
                        if w == node:
                            break
                    if len(component) > 1:
                        found.append(sorted(component))
            elif child not in index:
                index[child] = low[child] = len(index)
                stack.append(child)
                on_stack.add(child)
                work.append((child, iter(sorted(graph[child]))))
            elif child in on_stack:
                low[node] = min(low[node], index[child])

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return sorted(found)


def shortest_cycle(graph: dict[str, dict[str, str]], component: list[str]) -> list[str]:
    """A shortest cycle through the first module of a strongly connected component (breadth first)."""
    start, inside = component[0], set(component)
    parents: dict[str, str] = {}
    frontier = [start]
    while frontier:
        nxt = []
        for v in frontier:
            for w in sorted(graph[v]):
                if w == start:
                    path = [v]
                    while path[-1] != start:
                        path.append(parents[path[-1]])
                    return [start, *reversed(path[:-1]), start]
                if w in inside and w not in parents:
                    parents[w] = v
                    nxt.append(w)
        frontier = nxt
    raise AssertionError(f"{component} is not strongly connected")


def describe_cycles(graph: dict[str, dict[str, str]]) -> list[str]:
    """Per knot of modules: a shortest cycle through it, then every arrow inside it (one of them must go)."""
    lines = []
    for component in strongly_connected(graph):
        cycle = shortest_cycle(graph, component)
        inside = [f"{a} -> {b} ({where})" for a in component for b, where in sorted(graph[a].items())
                  if b in component]
        lines.append(f"cycle {' -> '.join(cycle)}; the {len(inside)} arrows among its {len(component)} modules:\n    "
                     + "\n    ".join(inside))
    return lines


def test_no_import_cycle_in_the_package():
    cycles = describe_cycles(import_graph(parse_package()))
    print("\n".join(cycles))
    assert not cycles, "import cycles (an import inside a function counts too):\n" + "\n".join(cycles)


# -- private names


def private(name: str) -> bool:
    return name.startswith("_") and not (name.startswith("__") and name.endswith("__"))


def private_uses(src: Source) -> list[str]:
    """``file:line: name`` for every private name this module takes from another package module: imported
    (``from scvc_lightning.a import _b``, ``import scvc_lightning._a``) or read as an attribute of an imported
    module (``import scvc_lightning.a as m`` then ``m._b``)."""
    found = []
    modules = src.modules
    for node in ast.walk(src.tree):
        if isinstance(node, ast.ImportFrom):
            base = src.absolute(node)
            if base.split(".")[0] != "scvc_lightning" or base == src.name:
                continue
            found += [f"{src.where(node)}: from {base} import {a.name}" for a in node.names
                      if private(a.name) or any(private(p) for p in base.split("."))]
        elif isinstance(node, ast.Import):
            found += [f"{src.where(node)}: import {a.name}" for a in node.names
                      if a.name.split(".")[0] == "scvc_lightning" and any(private(p) for p in a.name.split("."))]
    bound = src.bindings()
    for node in ast.walk(src.tree):
        if isinstance(node, ast.Attribute) and private(node.attr):
            owner = src.dotted(node.value, bound)
            if owner in modules and owner != src.name:
                found.append(f"{src.where(node)}: {owner}.{node.attr}")
    return found


def test_no_module_takes_a_private_name_of_another():
    found = [use for src in parse_package().values() for use in private_uses(src)]
    print("\n".join(found))
    assert not found, "private names used across modules (make them public or move the code):\n" + "\n".join(found)


# -- print in library modules

PRINTING = ("scvc_lightning.cli", "scvc_lightning.commands", "scvc_lightning.benchmarks.__main__")


def is_library(name: str) -> bool:
    """Everything but the commands (``cli.py``, ``commands/``) and ``python -m scvc_lightning.benchmarks``."""
    return not any(name == p or name.startswith(p + ".") for p in PRINTING)


def prints(src: Source) -> list[str]:
    """``file:line`` of every use of ``print`` (a call, or ``print`` passed on) outside an
    ``if __name__ == "__main__":`` block."""
    return [src.where(node) for node in walk_runtime(src.tree, skip_main=True)
            if isinstance(node, ast.Name) and node.id == "print" and isinstance(node.ctx, ast.Load)]


def test_library_modules_do_not_print():
    found = [where for name, src in parse_package().items() if is_library(name) for where in prints(src)]
    print("\n".join(found))
    assert not found, "print in a library module (the library logs or returns, commands print):\n" + "\n".join(found)


# -- unpickling

UNPICKLE_OK = re.compile(r"#\s*unpickle-ok:\s*\S")  # the exemption marker, with its reason
# what reads a pickle: the standard library's readers, and libraries whose purpose is moving code (any use)
PICKLE_READERS = {f"{m}.{f}" for m in ("pickle", "_pickle", "cPickle") for f in ("load", "loads", "Unpickler")} | {
    "joblib.load", "pandas.read_pickle", "shelve.open", "shelve.DbfilenameShelf", "shelve.Shelf"}
CODE_MOVERS = ("cloudpickle", "dill")


def keyword(call: ast.Call, name: str) -> ast.AST | None:
    return next((k.value for k in call.keywords if k.arg == name), None)


def is_constant(node: ast.AST | None, value: bool) -> bool:
    return isinstance(node, ast.Constant) and node.value is value


def unpickling_calls(src: Source) -> list[str]:
    """``file:line: what`` for every read that can run code a file carries: ``torch.load`` (and Lightning's
    ``load_from_checkpoint``) without ``weights_only=True`` written out, ``numpy.load`` with ``allow_pickle`` other
    than ``False``, the pickle readers (``pickle.load``, ``pickle.loads``, ``Unpickler``, ``joblib.load``,
    ``pandas.read_pickle``, ``shelve``), called or passed on, and any use of cloudpickle or dill. A line of the
    expression ending in ``# unpickle-ok: <reason>`` exempts it."""
    bound = src.bindings()
    found = []
    for node in ast.walk(src.tree):
        what = None
        if isinstance(node, ast.Call):
            name = src.dotted(node.func, bound) or ""
            if name in ("torch.load", "torch.serialization.load") or name.endswith(".load_from_checkpoint"):
                if not is_constant(keyword(node, "weights_only"), True):
                    what = f"{name} without weights_only=True"
            elif name == "numpy.load":
                allow = keyword(node, "allow_pickle")
                if allow is not None and not is_constant(allow, False):
                    what = f"{name} with allow_pickle={ast.unparse(allow)}"
        elif isinstance(node, (ast.Attribute, ast.Name)) and isinstance(node.ctx, ast.Load):
            name = src.dotted(node, bound) or ""
            if name in PICKLE_READERS or (isinstance(node, ast.Name) and name.split(".")[0] in CODE_MOVERS):
                what = name
        if what is not None:
            span = src.lines[node.lineno - 1:(node.end_lineno or node.lineno)]
            if not any(UNPICKLE_OK.search(line) for line in span):
                found.append((node.lineno, f"{src.where(node)}: {what}"))
    return [text for _, text in sorted(found)]


def test_no_reader_unpickles_without_restriction():
    found = [use for src in parse_package().values() for use in unpickling_calls(src)]
    print("\n".join(found))
    assert not found, ("reads that can unpickle (use weights_only=True / allow_pickle=False, or end the line with "
                       "`# unpickle-ok: <reason>`):\n" + "\n".join(found))


# -- exceptions


BUILTIN_EXCEPTIONS = {n for n, v in vars(builtins).items() if isinstance(v, type) and issubclass(v, BaseException)}
BUILTIN_WARNINGS = {n for n in BUILTIN_EXCEPTIONS if issubclass(getattr(builtins, n), Warning)}


def exception_classes(sources: dict[str, Source]) -> dict[str, tuple[list[str], str]]:
    """Every class of the package: qualified name -> (qualified bases, file:line); names a base by where it is
    defined, following re-exports through package ``__init__`` imports."""
    defined: dict[str, tuple[list[str], str]] = {}
    reexports: dict[str, str] = {}
    for name, src in sources.items():
        bound = src.bindings()
        local = {n.name for n in src.tree.body if isinstance(n, ast.ClassDef)}
        for n in src.tree.body:
            if isinstance(n, (ast.Import, ast.ImportFrom)):
                for a in n.names:
                    local_name = a.asname or a.name
                    if local_name in bound:
                        reexports[f"{name}.{local_name}"] = bound[local_name]
        for node in ast.walk(src.tree):
            if isinstance(node, ast.ClassDef):
                bases = []
                for b in node.bases:
                    dotted = src.dotted(b, bound) or ""
                    bases.append(f"{name}.{dotted}" if dotted in local else dotted)
                defined[f"{name}.{node.name}"] = (bases, src.where(node))

    def canonical(qualified: str) -> str:
        seen = set()
        while qualified in reexports and qualified not in defined and qualified not in seen:
            seen.add(qualified)
            qualified = reexports[qualified]
        return qualified

    return {k: ([canonical(b) for b in bases], where) for k, (bases, where) in defined.items()}


def ancestors(cls: str, classes: dict[str, tuple[list[str], str]]) -> set[str]:
    out, todo = set(), [cls]
    while todo:
        for base in classes.get(todo.pop(), ([], ""))[0]:
            if base not in out:
                out.add(base)
                todo.append(base)
    return out


def is_exception(cls: str, classes: dict[str, tuple[list[str], str]]) -> bool:
    """A package class with a builtin exception among its ancestors, or a third-party one named ``...Error`` or
    ``...Exception`` (third-party modules are not imported here)."""
    return any(a in BUILTIN_EXCEPTIONS or (a.split(".")[0] != "scvc_lightning" and
                                           a.rsplit(".", 1)[-1].endswith(("Error", "Exception")))
               for a in ancestors(cls, classes))


BASE_EXCEPTION = "scvc_lightning.errors.SCVCError"


def exceptions_outside_the_base(sources: dict[str, Source]) -> list[str]:
    """``file:line: class`` for every exception class that does not derive from :data:`BASE_EXCEPTION`.

    Warnings are not errors and are left out. So are private classes (``_NotPlain``): a private class never leaves
    its module by name (test_no_module_takes_a_private_name_of_another), so it is a signal inside one module that
    no command can meet, not an error a user is shown."""
    classes = exception_classes(sources)
    return [f"{where}: {cls} (bases {bases})" for cls, (bases, where) in sorted(classes.items())
            if cls != BASE_EXCEPTION and is_exception(cls, classes) and not private(cls.rsplit(".", 1)[-1])
            and not ancestors(cls, classes) & BUILTIN_WARNINGS
            and BASE_EXCEPTION not in ancestors(cls, classes)]


def test_every_exception_of_the_package_derives_from_scvc_error():
    found = exceptions_outside_the_base(parse_package())
    print("\n".join(found))
    assert not found, (f"exception classes outside {BASE_EXCEPTION} (keep the builtin base too, e.g. "
                       "`class ShardError(SCVCError, RuntimeError)`):\n" + "\n".join(found))


# -- the checks see what they are for (a small package written into tmp_path)


def write_package(root: Path, files: dict[str, str]) -> dict[str, Source]:
    """``files``: path under ``root/scvc_lightning`` -> source; returns the parsed package."""
    for name, text in {"__init__.py": "", **files}.items():
        path = root / "scvc_lightning" / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
    return parse_package(root)


def test_the_cycle_check_sees_arrows_in_functions_lazy_tables_and_dispatch_tables(tmp_path):
    sources = write_package(tmp_path / "src", {
        "a.py": "def f():\n    from scvc_lightning import b\n",                    # a function-level import
        "b.py": "from scvc_lightning.c import X\n",                                  # a name of a module
        "c.py": "import scvc_lightning.lazy as lazy\nX = 1\n",
        "lazy/__init__.py": "_EXPORTS = {'g': 'mod'}\n\ndef __getattr__(name):\n    import importlib\n"
                            "    return getattr(importlib.import_module(f'{__name__}.{_EXPORTS[name]}'), name)\n",
        "lazy/mod.py": "from scvc_lightning.a import f as g\n",
        "typing_only.py": "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from scvc_lightning import a\n",
        "d.py": "import scvc_lightning.typing_only\n",
        "cli.py": "import importlib\nTABLE = {'x': 'scvc_lightning.e'}\n"
                  "def main(n):\n    return importlib.import_module(TABLE[n])\n",
        "e.py": "from scvc_lightning import cli\n",
    })
    graph = import_graph(sources)
    assert "scvc_lightning.a" not in graph["scvc_lightning.typing_only"]  # typing-only imports never run
    assert strongly_connected(graph) == [
        ["scvc_lightning.a", "scvc_lightning.b", "scvc_lightning.c", "scvc_lightning.lazy", "scvc_lightning.lazy.mod"],
        ["scvc_lightning.cli", "scvc_lightning.e"]]
    (first, second) = describe_cycles(graph)
    assert "scvc_lightning.a -> scvc_lightning.b (src/scvc_lightning/a.py:2)" in first
    assert "scvc_lightning.lazy -> scvc_lightning.lazy.mod (src/scvc_lightning/lazy/__init__.py:1)" in first
    assert second.startswith("cycle scvc_lightning.cli -> scvc_lightning.e -> scvc_lightning.cli")


def test_the_private_check_sees_imports_and_attribute_reads(tmp_path):
    sources = write_package(tmp_path / "src", {
        "a.py": "_hidden = 1\nshown = _hidden\n",
        "b.py": "from scvc_lightning.a import _hidden, shown\n",
        "c.py": "import scvc_lightning.a as m\nimport scvc_lightning.a\n"
                "x = m._hidden + scvc_lightning.a._hidden + m.shown\nd = m.__doc__\n",
        "d.py": "def f():\n    from scvc_lightning import a\n    return a._hidden\n",
    })
    found = sorted(use for src in sources.values() for use in private_uses(src))
    assert found == ["src/scvc_lightning/b.py:1: from scvc_lightning.a import _hidden",
                     "src/scvc_lightning/c.py:3: scvc_lightning.a._hidden",
                     "src/scvc_lightning/c.py:3: scvc_lightning.a._hidden",
                     "src/scvc_lightning/d.py:3: scvc_lightning.a._hidden"]


def test_the_print_check_spares_commands_and_main_blocks(tmp_path):
    sources = write_package(tmp_path / "src", {
        "lib.py": "def f(log=print):\n    print('x')\n\nif __name__ == '__main__':\n    print(f())\n",
        "cli.py": "print('ok')\n", "commands/__init__.py": "", "commands/run.py": "print('ok')\n",
        "benchmarks/__init__.py": "", "benchmarks/__main__.py": "print('ok')\n", "benchmarks/row.py": "print(1)\n",
    })
    found = [where for name, src in sources.items() if is_library(name) for where in prints(src)]
    assert sorted(found) == ["src/scvc_lightning/benchmarks/row.py:1", "src/scvc_lightning/lib.py:1",
                             "src/scvc_lightning/lib.py:2"]


def test_the_unpickle_scan_sees_each_form_and_honours_the_marker(tmp_path):
    sources = write_package(tmp_path / "src", {"io.py": "\n".join([
        "import pickle, torch, numpy as np",
        "from torch import load",
        "import cloudpickle",
        "a = torch.load('x')",
        "b = torch.load('x', weights_only=False)",
        "c = load('x', weights_only=True)",
        "d = np.load('x', allow_pickle=True)",
        "e = np.load('x', allow_pickle=False)",
        "f = pickle.loads(b'')",
        "g = cloudpickle.dumps(1)",
        "h = SomeModule.load_from_checkpoint('x')",
        "i = torch.load('x')  # unpickle-ok: the flag --trust-checkpoint says it unpickles",
        "j = torch.load('x')  # unpickle-ok:",
        "k = pickle.UnpicklingError",
        "opts = dict(weights_only=True)",
        "m = torch.load('x', **opts)",
    ]) + "\n"})
    found = unpickling_calls(sources["scvc_lightning.io"])
    assert [f.split(": ", 1)[0].rsplit(":", 1)[1] for f in found] == ["4", "5", "7", "9", "10", "11", "13", "16"]
    assert found[0] == "src/scvc_lightning/io.py:4: torch.load without weights_only=True"


def test_the_exception_check_follows_bases_across_modules_and_re_exports(tmp_path):
    sources = write_package(tmp_path / "src", {
        "errors.py": "class SCVCError(Exception):\n    pass\n",
        "proto/__init__.py": "from scvc_lightning.proto.carve import CarveError\n",
        "proto/carve.py": "from scvc_lightning.errors import SCVCError\n\n"
                          "class CarveError(SCVCError, ValueError):\n    pass\n",
        "leaf.py": "from scvc_lightning.proto import CarveError\nimport scvc_lightning.errors as e\n\n"
                   "class Narrow(CarveError):\n    pass\n\nclass Dotted(e.SCVCError, KeyError):\n    pass\n\n"
                   "class Plain(RuntimeError):\n    pass\n\nclass Deeper(Plain):\n    pass\n\n"
                   "class Noted(UserWarning):\n    pass\n\nclass _Signal(Exception):\n    pass\n\n"
                   "class Thing:\n    pass\n\nclass Foreign(torch.OutOfMemoryError):\n    pass\n",
    })
    assert [f.split(": ")[1].split(" ")[0] for f in exceptions_outside_the_base(sources)] == [
        "scvc_lightning.leaf.Deeper", "scvc_lightning.leaf.Foreign", "scvc_lightning.leaf.Plain"]
