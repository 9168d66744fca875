"""The package's layers (docs/architecture.md, "Layers"): no module imports a higher layer at run time, no import
cycle between modules or between rooms (the entries of LAYERS), and no module over MAX_MODULE_LINES lines.

Every import counts, also those inside functions (an import moved into a function still ties the two modules). An
import under ``if TYPE_CHECKING:`` (annotations, never run) may point up a layer, but it counts for cycles: a circle
through a type-only import is still two modules that cannot be read one before the other.
"""

from __future__ import annotations

import ast
from collections.abc import Callable
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "vqff_ns"

LAYERS: dict[int, tuple[str, ...]] = {
    1: ("errors", "io", "devices", "identity", "distributed"),
    2: ("vqff", "vqff_streams", "encoders", "render", "kernels", "synthetic"),
    3: ("quantize", "query"),
    4: ("data", "fields", "models", "viewer"),
    5: ("runs", "export", "eval", "eqa", "lifting", "configs", "synthetic.world_clip"),
    6: ("recipes",),
    7: ("scripts",),
}
"""Layer of each room of vqff_ns: a top-level module or sub-package, or a deeper sub-package named on its own
(``synthetic.world_clip`` trains and evaluates an encoder through ``data``: above the world it is cut from). A module
belongs to the longest room name that is a prefix of it. The package ``__init__`` re-exports lazily."""

MAX_MODULE_LINES = 600
"""Longest module, in lines (issue 28: a module past this holds more than one role)."""

OVERSIZED_ALLOWED: dict[str, str] = {}
"""Modules over MAX_MODULE_LINES for now (path relative to the repository -> what is to be split out)."""


LOCAL_IMPORTS_SKIPPED: tuple[str, ...] = ()
"""Files whose function-local imports the check below does not cover (none)."""

LOCAL_IMPORTS_ALLOWED: dict[tuple[str, str], str] = {
    (
        "vqff_ns/kernels/hashgrid.py",
        "vqff_ns.kernels",
    ): "the Triton kernel bodies import triton: only where a kernel runs",
    ("vqff_ns/kernels/heads.py", "vqff_ns.kernels"): "the Triton kernel bodies import triton: only where a kernel runs",
    (
        "vqff_ns/kernels/segments.py",
        "vqff_ns.kernels",
    ): "the Triton kernel bodies import triton: only where a kernel runs",
    ("vqff_ns/models/splats.py", "vqff_ns.render.rasterize"): "gsplat behind it: the entry points stay cheap",
    ("vqff_ns/quantize/superpixels.py", "vqff_ns.quantize.local"): "SLIC runs on numpy: torch only for the guide",
    ("vqff_ns/viewer/relevancy.py", "vqff_ns.encoders"): "open_clip, only when a prompt is typed in the viewer",
    ("vqff_ns/__init__.py", "vqff_ns.vqff"): "the package re-exports lazily: `import vqff_ns` loads no numpy",
    ("vqff_ns/eqa/cli.py", "vqff_ns.eqa.outputs"): "the EQA CLI loads no numpy, torch or PIL before main()",
    ("vqff_ns/eqa/cli.py", "vqff_ns.eqa.selection"): "the EQA CLI loads no numpy, torch or PIL before main()",
    ("vqff_ns/eqa/cli.py", "vqff_ns.vqff"): "the EQA CLI loads no numpy, torch or PIL before main()",
    ("vqff_ns/eqa/openeqa.py", "vqff_ns.eqa.outputs"): "the EQA CLI imports openeqa: no numpy before main()",
    ("vqff_ns/eqa/openeqa.py", "vqff_ns.eqa.selection"): "the EQA CLI imports openeqa: no numpy before main()",
    ("vqff_ns/eqa/openeqa.py", "vqff_ns.io"): "the EQA CLI imports openeqa: no numpy before main()",
    ("vqff_ns/eqa/openeqa.py", "vqff_ns.query.masks"): "the EQA CLI imports openeqa: no torch before main()",
    ("vqff_ns/eqa/openeqa.py", "vqff_ns.vqff"): "the EQA CLI imports openeqa: no numpy before main()",
    ("vqff_ns/query/masks.py", "vqff_ns.encoders"): "the text encoders load nerfstudio and open_clip",
    ("vqff_ns/query/masks.py", "vqff_ns.encoders.openclip"): "the text encoders load nerfstudio and open_clip",
    ("vqff_ns/runs.py", "vqff_ns.data.dataparser"): "nerfstudio's data parsers, only to load a run",
    (
        "vqff_ns/scripts/vqff.py",
        "vqff_ns.recipes.demo",
    ): "nerfstudio's trainer and splatfacto: seconds at every ns-vqff",
}
"""Function-local imports of the package that stay (file, imported module -> why): a heavy library behind the module,
or an entry module kept cheap. A file's other dependencies on the package are imported at its top (STYLE 11)."""


def module_paths(root: Path, package: str) -> dict[str, Path]:
    """Dotted module name -> file of every module of ``package`` (a folder under ``root``)."""
    out = {}
    for path in (root / package).rglob("*.py"):
        parts = path.relative_to(root).with_suffix("").parts
        out[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return out


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"
    )


class _Imports(ast.NodeVisitor):
    """Names imported anywhere in a module, the run-time ones and those under ``if TYPE_CHECKING:`` apart."""

    def __init__(self) -> None:
        self.names: list[str] = []
        self.type_only: list[str] = []
        self._in_type_checking = 0

    def visit_If(self, node: ast.If) -> None:
        if _is_type_checking(node.test):
            self._in_type_checking += 1
            for child in node.body:
                self.visit(child)
            self._in_type_checking -= 1
            for child in node.orelse:
                self.visit(child)
            return
        self.generic_visit(node)

    def _add(self, names: list[str]) -> None:
        (self.type_only if self._in_type_checking else self.names).extend(names)

    def visit_Import(self, node: ast.Import) -> None:
        self._add([a.name for a in node.names])

    def visit_ImportFrom(self, node: ast.ImportFrom) -> None:
        assert node.level == 0, "vqff_ns uses absolute imports"
        self._add([node.module or ""] + [f"{node.module}.{a.name}" for a in node.names])


def function_local_imports(modules: dict[str, Path], package: str, root: Path) -> set[tuple[str, str]]:
    """(file relative to ``root``, imported module) of every import of ``package`` inside a function."""
    found = set()
    for path in modules.values():
        for fn in ast.walk(ast.parse(path.read_text())):
            if not isinstance(fn, ast.FunctionDef | ast.AsyncFunctionDef):
                continue
            for node in ast.walk(fn):
                names = [node.module or ""] if isinstance(node, ast.ImportFrom) else []
                names += [a.name for a in node.names] if isinstance(node, ast.Import) else []
                found.update(
                    (path.relative_to(root).as_posix(), n) for n in names if n == package or n.startswith(package + ".")
                )
    return found


def local_imports_not_allowed(
    found: set[tuple[str, str]], allowed: dict[tuple[str, str], str], skipped: tuple[str, ...]
) -> list[tuple[str, str]]:
    return sorted(k for k in found if k not in allowed and not k[0].startswith(skipped))


def import_graphs(modules: dict[str, Path], package: str) -> tuple[dict[str, set[str]], dict[str, set[str]]]:
    """(run-time, type-only) graphs: module -> the modules of ``package`` it imports (``package`` itself left out)."""

    def resolve(name: str) -> str | None:
        while name and name not in modules:
            name = name.rpartition(".")[0]
        return name or None

    def targets(names: list[str], module: str) -> set[str]:
        found = {resolve(n) for n in names if n.startswith(package + ".")}
        return {m for m in found if m and m not in (module, package)}

    runtime, type_only = {}, {}
    for module, path in modules.items():
        visitor = _Imports()
        visitor.visit(ast.parse(path.read_text()))
        runtime[module] = targets(visitor.names, module)
        type_only[module] = targets(visitor.type_only, module) - runtime[module]
    return runtime, type_only


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import cycle of ``graph`` as ``[a, b, ..., a]``, or None (depth-first search, nodes in sorted order)."""
    state: dict[str, int] = {}
    path: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        path.append(node)
        for target in sorted(graph.get(node, ())):
            if state.get(target) == 1:
                return path[path.index(target) :] + [target]
            if target not in state:
                cycle = visit(target)
                if cycle:
                    return cycle
        path.pop()
        state[node] = 2
        return None

    for node in sorted(graph):
        if node not in state:
            cycle = visit(node)
            if cycle:
                return cycle
    return None


def room_of(module: str) -> str | None:
    """The LAYERS entry ``module`` belongs to (the longest one that is a prefix of its name under vqff_ns); None for
    the package itself."""
    if module == "vqff_ns":
        return None
    name = module.removeprefix("vqff_ns.")
    rooms = [r for names in LAYERS.values() for r in names if name == r or name.startswith(r + ".")]
    if not rooms:
        raise AssertionError(f"{module} is in no layer: add it to LAYERS here and to docs/architecture.md")
    return max(rooms, key=len)


def layer(module: str) -> int:
    room = room_of(module) or ""
    return next(number for number, names in LAYERS.items() if room in names)


def room_graph(graph: dict[str, set[str]], room: Callable[[str], str | None] = room_of) -> dict[str, set[str]]:
    """The import graph between rooms: room -> the other rooms its modules import (``room``: a module's room, None
    for the package ``__init__``, which re-exports lazily)."""
    out: dict[str, set[str]] = {}
    for module, targets in graph.items():
        here = room(module)
        if here is not None:
            out.setdefault(here, set()).update(r for r in map(room, targets) if r is not None and r != here)
    return out


MODULES = module_paths(PACKAGE.parent, "vqff_ns")
RUNTIME, TYPE_ONLY = import_graphs(MODULES, "vqff_ns")
ALL_IMPORTS = {m: RUNTIME[m] | TYPE_ONLY[m] for m in MODULES}


@pytest.mark.parametrize("module", sorted(m for m in MODULES if m != "vqff_ns"))
def test_no_module_imports_a_higher_layer(module):
    higher = sorted(m for m in RUNTIME[module] if layer(m) > layer(module))
    assert not higher, f"{module} (layer {layer(module)}) imports higher layers at run time: {higher}"


def test_no_import_cycles_type_checking_imports_counted():
    cycle = find_cycle(ALL_IMPORTS)
    assert cycle is None, "import cycle: " + " -> ".join(cycle)


def test_no_cycles_between_rooms():
    cycle = find_cycle(room_graph(ALL_IMPORTS))
    assert cycle is None, "rooms import each other in a circle: " + " -> ".join(cycle)


def test_modules_are_at_most_600_lines():
    root = PACKAGE.parent
    sizes = {str(p.relative_to(root)): len(p.read_text().splitlines()) for p in MODULES.values()}
    over = {p: n for p, n in sorted(sizes.items()) if n > MAX_MODULE_LINES and p not in OVERSIZED_ALLOWED}
    assert not over, f"modules over {MAX_MODULE_LINES} lines (split them by role): {over}"
    stale = {p: sizes.get(p) for p in OVERSIZED_ALLOWED if sizes.get(p, 0) <= MAX_MODULE_LINES}
    assert not stale, f"allowed oversized modules that are no longer over {MAX_MODULE_LINES} lines: {stale}"


def test_the_packages_own_imports_are_at_the_top_of_files():
    found = function_local_imports(MODULES, "vqff_ns", PACKAGE.parent)
    local = local_imports_not_allowed(found, LOCAL_IMPORTS_ALLOWED, LOCAL_IMPORTS_SKIPPED)
    assert not local, (
        "imports of vqff_ns inside functions (import them at the top of the file, or add the pair to "
        f"LOCAL_IMPORTS_ALLOWED with its reason): {local}"
    )
    stale = sorted(k for k in LOCAL_IMPORTS_ALLOWED if k not in found)
    assert not stale, f"LOCAL_IMPORTS_ALLOWED entries no longer imported inside a function: {stale}"


def _write(root: Path, files: dict[str, str]) -> None:
    for name, text in files.items():
        path = root / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)


def test_the_detector_finds_a_planted_cycle_through_a_type_checking_import(tmp_path):
    """A planted package whose two modules import each other, one of them only for annotations and one inside a
    function: the detector reports the circle with the type-only edge counted, and not without it."""
    _write(
        tmp_path,
        {
            "planted/__init__.py": "",
            "planted/a.py": "def f():\n    from planted.b import g\n    return g\n",
            "planted/b.py": "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from planted.a import f\n",
            "planted/c.py": "import planted.a\n",
        },
    )
    modules = module_paths(tmp_path, "planted")
    runtime, type_only = import_graphs(modules, "planted")
    assert runtime["planted.a"] == {"planted.b"} and type_only["planted.b"] == {"planted.a"}
    assert find_cycle(runtime) is None
    everything = {m: runtime[m] | type_only[m] for m in modules}
    assert find_cycle(everything) == ["planted.a", "planted.b", "planted.a"]


def test_the_detector_finds_a_planted_cycle_between_packages(tmp_path):
    """Sub-packages whose modules form no module cycle but whose packages import each other."""
    _write(
        tmp_path,
        {
            "planted/__init__.py": "",
            "planted/low/__init__.py": "",
            "planted/low/x.py": "from planted.high.y import Y\n",
            "planted/high/__init__.py": "",
            "planted/high/y.py": "Y = 1\n",
            "planted/high/z.py": "from planted.low.x import Y\n",
        },
    )
    modules = module_paths(tmp_path, "planted")
    runtime, _ = import_graphs(modules, "planted")
    assert find_cycle(runtime) is None

    def package_of(module: str) -> str | None:
        return module.split(".")[1] if "." in module else None

    packages = room_graph(runtime, package_of)
    assert packages == {"low": {"high"}, "high": {"low"}}
    assert find_cycle(packages) == ["high", "low", "high"]


def test_the_checker_sees_function_level_imports():
    """A cycle closed by an import inside a function is still found (the check would be vacuous otherwise)."""
    visitor = _Imports()
    visitor.visit(
        ast.parse(
            "def f():\n    from vqff_ns.query.masks import QueryEngine\nif TYPE_CHECKING:\n    import vqff_ns.runs\n"
        )
    )
    assert visitor.names == ["vqff_ns.query.masks", "vqff_ns.query.masks.QueryEngine"]
    assert visitor.type_only == ["vqff_ns.runs"]


def test_the_local_import_check_catches_a_planted_one(tmp_path):
    """A method's import of the package is reported; an allowed pair, a skipped folder, a top-level import and one of
    another package are not."""
    _write(
        tmp_path,
        {
            "planted/__init__.py": "",
            "planted/low.py": "X = 1\n",
            "planted/top.py": "from planted.low import X\n",
            "planted/user.py": "import json\nclass C:\n    def m(self):\n        import json\n"
            "        from planted.low import X\n        return X\n",
            "planted/allowed.py": "def f():\n    from planted import low\n    return low\n",
            "planted/theirs/__init__.py": "",
            "planted/theirs/a.py": "async def g():\n    import planted.low\n",
        },
    )
    modules = module_paths(tmp_path, "planted")
    found = function_local_imports(modules, "planted", tmp_path)
    assert found == {
        ("planted/user.py", "planted.low"),
        ("planted/allowed.py", "planted"),
        ("planted/theirs/a.py", "planted.low"),
    }
    allowed = {("planted/allowed.py", "planted"): "planted re-exports lazily"}
    assert local_imports_not_allowed(found, allowed, ("planted/theirs/",)) == [("planted/user.py", "planted.low")]
