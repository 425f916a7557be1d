"""Fingerprints: the key of a stored program, computed from a function and its arguments without tracing.

A fingerprint covers the shapes and dtypes of the array arguments, every non-array value (static
structure, Python numbers, option objects), the code of the functions involved with their defaults and
closures, for user code the module globals they name, the stagejax source and the versions of its
libraries (`stagejax._cache` explains what the key does and does not see).
"""

from __future__ import annotations

import dataclasses
import enum
import functools
import hashlib
import importlib.metadata
import sys
import types
from collections.abc import Callable
from pathlib import Path

import jax
import numpy as np

# Libraries whose code may appear in a fingerprinted structure: their versions enter the key.
_LIBRARIES = ("jax", "jaxlib", "equinox", "diffrax", "lineax", "optimistix", "numpy")
_TRUSTED = ("stagejax", *_LIBRARIES, "builtins", "math", "functools", "operator", "jaxtyping", "ml_dtypes")


class _Untrusted(Exception):
    """The structure holds something whose behaviour a fingerprint cannot vouch for."""


def _trusted_module(name: str | None) -> bool:
    root = (name or "").split(".")[0]
    return root in _TRUSTED


@functools.cache
def _environment_digest() -> str:
    h = hashlib.sha256()
    package = Path(__file__).resolve().parent
    for path in sorted(package.rglob("*.py")):
        h.update(str(path.relative_to(package)).encode())
        h.update(path.read_bytes())
    for lib in _LIBRARIES:
        try:
            h.update(f"{lib}={importlib.metadata.version(lib)}".encode())
        except importlib.metadata.PackageNotFoundError:
            h.update(f"{lib}=none".encode())
    h.update(sys.version.encode())
    return h.hexdigest()


def _code(code: types.CodeType, out: list) -> None:
    out.append(("code", code.co_qualname, code.co_code, code.co_names, code.co_varnames))
    for const in code.co_consts:
        if isinstance(const, types.CodeType):
            _code(const, out)
        else:
            out.append(("const", repr(const)))


def _fingerprint(obj, out: list, const: bool, seen: dict) -> None:
    """Append tokens describing `obj` to `out`; arrays are shapes unless `const` (then values)."""
    if obj is None or isinstance(obj, bool | int | float | complex | str | bytes):
        out.append((type(obj).__name__, repr(obj)))
        return
    if isinstance(obj, jax.core.Tracer):
        raise _Untrusted("traced value")
    if isinstance(obj, jax.Array) and not const:  # its shape alone: no copy (it may span processes)
        out.append(("array", tuple(obj.shape), str(obj.dtype)))
        return
    if isinstance(obj, jax.Array) and not obj.is_fully_addressable:
        raise _Untrusted("values on other processes")
    if isinstance(obj, np.ndarray | jax.Array | np.generic):
        arr = np.asarray(obj)
        token = ("array", arr.shape, str(arr.dtype))
        out.append(token + ((hashlib.sha256(arr.tobytes()).hexdigest(),) if const else ()))
        return
    key = id(obj)
    if key in seen:
        out.append(("ref", seen[key]))
        return
    seen[key] = len(seen)
    if isinstance(obj, tuple | list):
        out.append((type(obj).__name__, len(obj)))
        for item in obj:
            _fingerprint(item, out, const, seen)
        return
    if isinstance(obj, dict):
        out.append(("dict", len(obj)))
        for k in sorted(obj, key=repr):
            out.append(("key", repr(k)))
            _fingerprint(obj[k], out, const, seen)
        return
    if isinstance(obj, enum.Enum):
        out.append(("enum", type(obj).__module__, type(obj).__qualname__, obj.name))
        return
    if isinstance(obj, type):
        out.append(("class", obj.__module__, obj.__qualname__))
        if not _trusted_module(obj.__module__):
            _user_class(obj, out, seen)
        return
    if isinstance(obj, types.FunctionType):
        out.append(("function", obj.__module__, obj.__qualname__))
        _code(obj.__code__, out)
        for part in (obj.__defaults__, obj.__kwdefaults__):
            _fingerprint(part, out, True, seen)
        for cell in obj.__closure__ or ():
            _fingerprint(cell.cell_contents, out, True, seen)
        if not _trusted_module(obj.__module__):
            _user_globals(obj, out, seen)
        return
    if isinstance(obj, types.ModuleType):
        if not _trusted_module(obj.__name__):
            raise _Untrusted(f"module {obj.__name__}")
        out.append(("module", obj.__name__))
        return
    if isinstance(obj, types.MethodType):
        _fingerprint(obj.__func__, out, const, seen)
        _fingerprint(obj.__self__, out, const, seen)
        return
    if isinstance(obj, functools.partial):
        out.append(("partial",))
        _fingerprint(obj.func, out, True, seen)
        _fingerprint(obj.args, out, True, seen)
        _fingerprint(obj.keywords, out, True, seen)
        return
    if isinstance(obj, types.BuiltinFunctionType | np.ufunc):
        module = getattr(obj, "__module__", None) or "builtins"
        if not _trusted_module(module):
            raise _Untrusted(f"builtin {obj!r}")
        out.append(("builtin", module, getattr(obj, "__qualname__", repr(obj))))
        return
    cls = type(obj)
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        # eqx.Module and plain dataclasses: the class, then every field; a static field is baked into
        # the program, so arrays there count by value.
        _fingerprint(cls, out, const, seen)
        for field in dataclasses.fields(obj):
            static = const or bool(field.metadata.get("static", False))
            out.append(("field", field.name))
            _fingerprint(getattr(obj, field.name), out, static, seen)
        return
    if callable(obj) and _trusted_module(getattr(obj, "__module__", None)):
        # Compiled JAX functions (jnp.sin, ...) and other library callables: their name and the version.
        out.append(("callable", cls.__module__, cls.__qualname__, getattr(obj, "__qualname__", "")))
        wrapped = getattr(obj, "__wrapped__", None)
        if isinstance(wrapped, types.FunctionType):
            _fingerprint(wrapped, out, True, seen)
        return
    raise _Untrusted(f"{cls.__module__}.{cls.__qualname__}")


def _global_names(code: types.CodeType) -> set[str]:
    names = set(code.co_names)
    for const in code.co_consts:
        if isinstance(const, types.CodeType):
            names |= _global_names(const)
    return names


def _user_globals(fn: types.FunctionType, out: list, seen: dict) -> None:
    # The source of stagejax and of its libraries is pinned by the key; a user's function is not, so the
    # module globals it names count by value (a constant changed by a script's arguments changes the key).
    for name in sorted(_global_names(fn.__code__)):
        if name in fn.__globals__:
            out.append(("global", name))
            _fingerprint(fn.__globals__[name], out, True, seen)


def _user_class(cls: type, out: list, seen: dict) -> None:
    # A user's class (an eqx.Module of their dynamics, say): its bases, its methods' code and its class
    # constants.
    for base in cls.__bases__:
        _fingerprint(base, out, True, seen)
    for name, value in sorted(vars(cls).items()):
        if isinstance(value, staticmethod | classmethod):
            value = value.__func__
        if isinstance(value, property):
            value = (value.fget, value.fset)
        if isinstance(value, types.FunctionType | tuple) or not name.startswith("_"):
            out.append(("attribute", name))
            _fingerprint(value, out, True, seen)


def fingerprint(
    name: str, fn: Callable, args: tuple, options: dict | None, values: bool = False, sharing: tuple = ()
) -> str | None:
    """The stored-program key of `fn(*args)`, or None when the structure holds unvouched code.

    Arguments:
        values: let the arrays of `args` count by their values too, not by shape and dtype only.
        sharing: which array leaves of `args` are one array (`stagejax._shared_leaves`), part of the key.
    """
    out: list = [("name", name), ("env", _environment_digest()), ("backend", jax.default_backend())]
    out.append(("sharing", tuple(sharing)))
    out.append(("x64", bool(jax.config.jax_enable_x64)))
    out.append(("options", tuple(sorted((options or {}).items()))))
    try:
        _fingerprint(fn, out, True, {})
        _fingerprint(args, out, values, {})
    except _Untrusted:
        return None
    return hashlib.sha256(repr(out).encode()).hexdigest()
