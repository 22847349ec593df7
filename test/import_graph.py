"""The package's imports read from the source (``ast``), for test_layers.py and
test_package_xml.py: which module imports which, at module level or inside a function, and
which outside packages (ROS or not) each one needs.

Nothing is imported: the source is parsed, so the graph is that of the code as written,
including imports in functions that a test run may never reach.
"""

from __future__ import annotations

import ast
import re
from dataclasses import dataclass, field
from functools import cache
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
#: the package's top-level Python packages (setup.py's find_packages)
PACKAGES = ('eha_control', 'eha_sim', 'eha_msgs_py')

#: a top-level import name that comes from ROS 2 (its own package, declared in package.xml)
_ROS_NAME = re.compile(r'^(rclpy|rcl_\w+|rosidl_\w+|rpyutils|ament_index_python|'
                       r'\w+_msgs|\w+_srvs|\w+_interfaces)$')


def is_ros(top: str) -> bool:
    """True for a top-level module name that a ROS 2 package provides (``rclpy``,
    ``sensor_msgs``, ``std_srvs``, ``rcl_interfaces``, ``ament_index_python``, ...)."""
    return bool(_ROS_NAME.match(top))


@dataclass(frozen=True)
class Import:
    """One import statement's target, as seen from the importing module."""

    target: str  #: the module imported (an internal one resolved to its module)
    line: int
    module_level: bool  #: executed when the importer is imported (not in a function)
    type_checking: bool = False  #: under ``if TYPE_CHECKING:`` (never executed)


@dataclass
class Module:
    name: str
    path: Path
    imports: list[Import] = field(default_factory=list)

    @property
    def is_package(self) -> bool:
        return self.path.name == '__init__.py'


def module_name(path: Path, root: Path = REPO) -> str:
    parts = list(path.relative_to(root).with_suffix('').parts)
    if parts[-1] == '__init__':
        parts.pop()
    return '.'.join(parts)


def _files(root: Path) -> list[Path]:
    return sorted(p for pkg in PACKAGES for p in (root / pkg).rglob('*.py')
                  if '__pycache__' not in p.parts)


class _Visitor(ast.NodeVisitor):
    def __init__(self, mod: Module, known: set[str]) -> None:
        self.mod, self.known = mod, known
        self.depth = 0  #: > 0 inside a function (or a lambda)
        self.tc = 0  #: > 0 inside ``if TYPE_CHECKING:``

    def _add(self, target: str, node: ast.AST) -> None:
        self.mod.imports.append(Import(target, node.lineno, self.depth == 0, self.tc > 0))

    def _resolve(self, base: str, names: list[str]) -> list[str]:
        """``from base import a, b``: a submodule ``base.a`` if there is one, else ``base``."""
        out = []
        for n in names:
            sub = f'{base}.{n}'
            out.append(sub if sub in self.known else base)
        return out

    def visit_Import(self, node: ast.Import) -> None:
        for a in node.names:
            self._add(a.name, node)

    def visit_ImportFrom(self, node: ast.ImportFrom) -> None:
        if node.level:
            pkg = self.mod.name.split('.')
            if not self.mod.is_package:
                pkg = pkg[:-1]
            pkg = pkg[:len(pkg) - (node.level - 1)]
            base = '.'.join(pkg + ([node.module] if node.module else []))
        else:
            base = node.module or ''
        if base == '__future__':
            return
        for t in dict.fromkeys(self._resolve(base, [a.name for a in node.names])):
            self._add(t, node)

    def _function(self, node: ast.AST) -> None:
        self.depth += 1
        self.generic_visit(node)
        self.depth -= 1

    visit_FunctionDef = visit_AsyncFunctionDef = visit_Lambda = _function

    def visit_If(self, node: ast.If) -> None:
        test = node.test
        tc = (isinstance(test, ast.Name) and test.id == 'TYPE_CHECKING') or (
            isinstance(test, ast.Attribute) and test.attr == 'TYPE_CHECKING')
        if tc:
            self.tc += 1
            for n in node.body:
                self.visit(n)
            self.tc -= 1
            for n in node.orelse:
                self.visit(n)
        else:
            self.generic_visit(node)


@cache
def modules(root: Path = REPO) -> dict[str, Module]:
    """Every module of the package, with its imports."""
    files = _files(root)
    mods = {module_name(p, root): Module(module_name(p, root), p) for p in files}
    known = set(mods)
    for m in mods.values():
        _Visitor(m, known).visit(ast.parse(m.path.read_text(encoding='utf-8'), str(m.path)))
    return mods


def internal(name: str) -> bool:
    return name.split('.')[0] in PACKAGES


def owner(name: str, known: set[str]) -> str:
    """The package module an internal import target belongs to (``a.b.C`` -> ``a.b``)."""
    while name and name not in known:
        name = name.rpartition('.')[0]
    return name


def external_imports(root: Path = REPO, *, files: list[Path] | None = None
                     ) -> dict[str, list[tuple[Path, int, bool]]]:
    """{top-level outside module: [(file, line, module_level), ...]} over ``files`` (default:
    the package's modules), ``__future__`` and the standard library left out."""
    import sys

    std = set(sys.stdlib_module_names)
    out: dict[str, list[tuple[Path, int, bool]]] = {}
    if files is None:
        pairs = [(m.path, m.imports) for m in modules(root).values()]
    else:
        pairs = []
        for p in files:
            m = Module(p.stem, p)
            _Visitor(m, set()).visit(ast.parse(p.read_text(encoding='utf-8'), str(p)))
            pairs.append((p, m.imports))
    for path, imps in pairs:
        for imp in imps:
            top = imp.target.split('.')[0]
            if not top or top in std or internal(imp.target):
                continue
            out.setdefault(top, []).append((path, imp.line, imp.module_level))
    return out
