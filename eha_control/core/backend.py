"""One source for the scalar loop and the vectorised batch: kernels over floats or arrays.

The plant step, the laws, the load observer and the flow estimator are each written once, as
a *kernel factory*: a function that takes the constants (plain floats, or NumPy arrays of
one value per run) and returns a closure over them.  ``@kernel`` compiles the factory twice:

* ``factory.scalar(...)`` for Python floats — the 1 kHz loop of the nodes and ``eha sim``;
* ``factory.vector(...)`` for NumPy arrays of N runs — ``eha robust``'s batch.

Inside a kernel, write arithmetic as usual and the four things that differ between floats
and arrays through these names:

* ``sel(cond, a, b)`` — ``a`` where ``cond`` holds, else ``b``.  For floats it is compiled
  into the conditional expression ``(a if cond else b)``, so only the chosen branch runs
  (``sel(root > 0.0, q / root, 0.0)`` never divides by zero) and it costs nothing; for arrays
  it is ``numpy.where`` (both branches are computed: run the batch under
  ``numpy.errstate(all='ignore')``).
* ``sin``, ``cos``, ``sqrt``, ``exp``, ``isfinite`` — ``math`` for floats, ``numpy`` for arrays.
* ``BACKEND`` — the backend being compiled, for a kernel that builds another one.

Anything else a kernel does (``for`` loops over a constant count, ``if`` on a constant flag
of the factory, tuples) works the same on both.  The compiled code keeps the source file and
line numbers, so tracebacks and profilers point at the kernel's own lines.
"""

from __future__ import annotations

import ast
import inspect
import math
import textwrap
from collections.abc import Callable
from typing import Any

import numpy as np

__all__ = ['BACKEND', 'SCALAR', 'VECTOR', 'Backend', 'cos', 'exp', 'isfinite', 'kernel', 'sel',
           'sin', 'sqrt']


def sel(cond: Any, a: Any, b: Any) -> Any:
    """``a`` where ``cond`` else ``b`` (only meaningful inside a ``@kernel``; see the module doc)."""
    return np.where(cond, a, b)


class Backend:
    """The names a kernel sees for one kind of number (floats or NumPy arrays)."""

    def __init__(self, name: str, names: dict[str, Any]) -> None:
        self.name = name
        self.names = names

    def __repr__(self) -> str:
        return f'Backend({self.name!r})'

    def full(self, n: int | None, value: float) -> Any:
        """``value`` for one loop (``n`` is None), else an array of ``n`` copies."""
        return value if n is None else np.full(n, value)

    def __getattr__(self, item: str) -> Any:
        try:
            return self.names[item]
        except KeyError:
            raise AttributeError(item) from None


SCALAR = Backend('scalar', {'sin': math.sin, 'cos': math.cos, 'sqrt': math.sqrt,
                            'exp': math.exp, 'isfinite': math.isfinite})
VECTOR = Backend('vector', {'sin': np.sin, 'cos': np.cos, 'sqrt': np.sqrt, 'exp': np.exp,
                            'isfinite': np.isfinite, 'sel': np.where})
SCALAR.names['BACKEND'] = SCALAR
VECTOR.names['BACKEND'] = VECTOR

# The names a kernel's module imports, so that its source reads (and lints) as plain Python;
# ``@kernel`` compiles each factory with the backend's own objects in their place.
BACKEND: Backend = SCALAR
sin, cos, sqrt, exp, isfinite = np.sin, np.cos, np.sqrt, np.exp, np.isfinite


class _SelToIfExp(ast.NodeTransformer):
    """``sel(c, a, b)`` -> ``(a if c else b)``."""

    def visit_Call(self, node: ast.Call) -> ast.AST:
        self.generic_visit(node)
        if isinstance(node.func, ast.Name) and node.func.id == 'sel':
            if len(node.args) != 3 or node.keywords:
                msg = f'sel() takes exactly three positional arguments (line {node.lineno})'
                raise SyntaxError(msg)
            cond, a, b = node.args
            return ast.copy_location(ast.IfExp(test=cond, body=a, orelse=b), node)
        return node


class Kernel:
    """A kernel factory compiled for both backends (``.scalar``, ``.vector``, ``.build``).

    Compiled on first use (after its module has finished loading, so a kernel may use any
    name of its module), once per backend."""

    def __init__(self, factory: Callable[..., Any]) -> None:
        self.factory = factory
        self.__doc__ = factory.__doc__
        self.__name__ = factory.__name__
        self.__wrapped__ = factory
        self._built: dict[str, Callable[..., Any]] = {}

    @property
    def scalar(self) -> Callable[..., Any]:
        """The factory compiled for floats."""
        return self._for(SCALAR)

    @property
    def vector(self) -> Callable[..., Any]:
        """The factory compiled for NumPy arrays."""
        return self._for(VECTOR)

    def _for(self, backend: Backend) -> Callable[..., Any]:
        fn = self._built.get(backend.name)
        if fn is None:
            fn = self._built[backend.name] = self._compile(self.factory, backend,
                                                           to_ifexp=backend is SCALAR)
        return fn

    def build(self, backend: Backend, *args: Any, **kwargs: Any) -> Any:
        """The factory for ``backend`` called with the constants."""
        return self._for(backend)(*args, **kwargs)

    def __call__(self, *args: Any, **kwargs: Any) -> Any:
        """The scalar build (the common case)."""
        return self._for(SCALAR)(*args, **kwargs)

    @staticmethod
    def _compile(factory: Callable[..., Any], backend: Backend, *, to_ifexp: bool
                 ) -> Callable[..., Any]:
        lines, first = inspect.getsourcelines(factory)
        source = textwrap.dedent(''.join(lines))
        tree = ast.parse(source)
        fdef = tree.body[0]
        if not isinstance(fdef, ast.FunctionDef):
            msg = f'@kernel needs a function, got {type(fdef).__name__}'
            raise TypeError(msg)
        fdef.decorator_list = []
        if to_ifexp:
            tree = _SelToIfExp().visit(tree)
        ast.fix_missing_locations(tree)
        ast.increment_lineno(tree, first - 1)
        namespace = dict(factory.__globals__)
        namespace.update(backend.names)
        code = compile(tree, inspect.getsourcefile(factory) or '<kernel>', 'exec')
        exec(code, namespace)  # noqa: S102 - our own source, recompiled for a backend
        built = namespace[fdef.name]
        built.__qualname__ = f'{factory.__qualname__}[{backend.name}]'
        return built


def kernel(factory: Callable[..., Any]) -> Kernel:
    """Compile a kernel factory for floats and for NumPy arrays (see the module doc)."""
    return Kernel(factory)
