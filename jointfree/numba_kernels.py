"""The numba plumbing of the compiled per-frame kernels (issue 11), in one place.

- :func:`njit_cached`: ``numba.njit(cache=True, ...)``, falling back to ``numba.njit(...)`` without
  the on-disk cache — with one :class:`NumbaCacheWarning` per process — when numba finds no writable
  cache directory (a read-only install with an unwritable ``NUMBA_CACHE_DIR``/HOME: numba then raises
  ``RuntimeError: cannot cache function ...: no locator available`` at decoration). Without the cache
  the kernels still work; they are compiled once per process instead of once per machine.
- :func:`lazy_module` and :func:`lazy_njit`: a kernel module, or a plain-Python kernel compiled, on
  first use, so that importing a module that *may* need a kernel does not import numba (measured:
  ``import numba`` ≈ 0.25 s CPU on the CI machine) — the bus drivers and the tools never pay it.

Every compiled kernel of the project goes through :func:`njit_cached` (``@njit_cached`` or
``@njit_cached(error_model="numpy")``). Kernels take C-contiguous *writable* float64 (or int64) arrays:
numba types a read-only array as a different type, so each read-only input would compile a second
variant (seconds) mid-loop; :func:`as_f64` gives that layout.
"""

from __future__ import annotations

import importlib
import threading
import warnings
from collections.abc import Callable
from types import ModuleType
from typing import Any, TypeVar, overload

import numpy as np

F = TypeVar("F", bound=Callable[..., Any])


class NumbaCacheWarning(RuntimeWarning):
    """numba found no writable cache directory: kernels compile once per process (seconds) instead
    of being loaded from the on-disk cache."""


_warned = False
_lock = threading.Lock()


def _warn_once(name: str, exc: BaseException) -> None:
    global _warned
    with _lock:
        if _warned:
            return
        _warned = True
    warnings.warn(
        f"numba has no writable cache directory ({exc}; first: {name}): the compiled kernels are "
        "compiled in every process (set NUMBA_CACHE_DIR to a writable directory to keep them)",
        NumbaCacheWarning,
        stacklevel=3,
    )


def _compile(fn: F, options: dict[str, Any]) -> F:
    import numba

    try:
        return numba.njit(cache=True, **options)(fn)
    except RuntimeError as exc:  # "cannot cache function …: no locator available for file …"
        if "cannot cache" not in str(exc):
            raise
        _warn_once(getattr(fn, "__qualname__", repr(fn)), exc)
        return numba.njit(**options)(fn)


@overload
def njit_cached(fn: F, /) -> F: ...
@overload
def njit_cached(fn: None = None, /, **options: Any) -> Callable[[F], F]: ...
def njit_cached(fn: F | None = None, /, **options: Any) -> F | Callable[[F], F]:
    """``numba.njit(cache=True, **options)`` that works without a writable cache directory (see the
    module docstring). Usable as ``@njit_cached`` or ``@njit_cached(error_model="numpy")``; the result
    is numba's dispatcher (``.py_func``, ``.signatures``)."""
    if fn is not None:
        return _compile(fn, options)
    return lambda f: _compile(f, options)


def lazy_module(name: str) -> Callable[[], ModuleType]:
    """A function returning module ``name`` (a kernel module that imports numba), imported on its first
    call — numba is imported only when a kernel is used."""
    box: list[ModuleType] = []

    def get() -> ModuleType:
        if not box:
            box.append(importlib.import_module(name))
        return box[0]

    get.__doc__ = f"The kernel module :mod:`{name}`, imported on first use (numba with it)."
    return get


def lazy_njit(fn: F, **options: Any) -> Callable[[], F]:
    """A function returning ``fn`` compiled by :func:`njit_cached` on its first call: the kernel's
    module stays importable without numba (the plain-Python ``fn`` is also its readable reference)."""
    box: list[F] = []

    def get() -> F:
        if not box:
            box.append(_compile(fn, options))
        return box[0]

    get.__doc__ = f"``{fn.__qualname__}`` compiled (numba, on first use)."
    return get


_I64 = np.dtype(np.int64)


def as_f64(a: Any) -> np.ndarray:
    """``a`` as a C-contiguous, writable float64 array — the kernels' one layout (``a`` itself when it
    already is one, else a copy): a read-only or strided array would compile another variant.

    Per-frame cost matters (called several times a control cycle): the common case is tested
    first, ≈0.2 µs, where ``np.require`` alone costs ≈1.3 µs."""
    # carray: C order, aligned, writable; dtype by its char ("d": float64) — numba's arrays carry an
    # equal but not identical dtype object
    if type(a) is np.ndarray and a.dtype.char == "d" and a.flags.carray:
        return a
    return np.require(a, np.float64, ("C", "W"))


def as_i64(a: Any) -> np.ndarray:
    """``a`` as a C-contiguous, writable int64 array (index arguments of the kernels)."""
    if type(a) is np.ndarray and a.dtype == _I64 and a.flags.carray:
        return a
    return np.require(a, np.int64, ("C", "W"))
