"""Typed, validated reading of TOML configuration.

A :class:`Section` wraps one TOML table and remembers its file and key path, so every error names
``file: key.path: what was expected, got what``. Readers take what they know with the typed getters and
then call :meth:`Section.finish`, which rejects unknown keys: a typo must never be ignored silently.

Robot, drive, camera, effects and setup configs are all read through this one class.
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from jointfree.errors import ConfigError

CONFIG_ROOT = Path(__file__).resolve().parent.parent / "configs"


def configs_dir() -> Path:
    """The shipped ``configs/`` folder (source tree or installed package)."""
    if CONFIG_ROOT.is_dir():
        return CONFIG_ROOT
    import importlib

    pkg = importlib.import_module("jointfree.configs")  # installed wheel: configs ship as package data
    return Path(str(pkg.__file__)).resolve().parent


def resolve_config(name_or_path: str | Path, kind: str) -> Path:
    """A shipped config name (``configs/<kind>/<name>.toml``) or a path to a TOML file."""
    p = Path(name_or_path)
    if p.suffix == ".toml" or p.exists() or "/" in str(name_or_path):
        if not p.is_file():
            raise ConfigError(str(p), "", "no such file")
        return p
    shipped = configs_dir() / kind / f"{name_or_path}.toml"
    if not shipped.is_file():
        names = sorted(q.stem for q in (configs_dir() / kind).glob("*.toml"))
        raise ConfigError(
            str(name_or_path), "", f"not a file and not a shipped {kind} config (known: {', '.join(names)})"
        )
    return shipped


def load_toml(path: str | Path) -> Section:
    """Parse a TOML file into a root :class:`Section`. Syntax errors become :class:`ConfigError`."""
    p = Path(path)
    try:
        with p.open("rb") as fh:
            data = tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError(str(p), "", "no such file") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(str(p), "", f"not valid TOML: {exc}") from None
    except OSError as exc:
        raise ConfigError(str(p), "", f"cannot read: {exc}") from None
    return Section(data, source=str(p), path="")


def _type_name(value: Any) -> str:
    if isinstance(value, bool):
        return "a boolean"
    if isinstance(value, (int, float)):
        return f"the number {value}"
    if isinstance(value, str):
        return f"the string {value!r}"
    if isinstance(value, list):
        return f"a list of {len(value)}"
    if isinstance(value, dict):
        return "a table"
    return type(value).__name__


class Section:
    """One TOML table with its provenance. Getters consume keys; :meth:`finish` rejects the rest."""

    def __init__(self, data: dict[str, Any], *, source: str, path: str) -> None:
        self.data = data
        self.source = source
        self.path = path
        self._used: set[str] = set()

    # -- provenance ---------------------------------------------------------------------------
    def key(self, name: str) -> str:
        return f"{self.path}.{name}" if self.path else name

    def error(self, name: str, problem: str) -> ConfigError:
        return ConfigError(self.source, self.key(name), problem)

    def has(self, name: str) -> bool:
        return name in self.data

    def _take(self, name: str, default: Any, required: bool) -> Any:
        self._used.add(name)
        if name not in self.data:
            if required:
                raise self.error(name, "missing (required)")
            return default
        return self.data[name]

    # -- typed getters ------------------------------------------------------------------------
    def string(self, name: str, default: str | None = None, *, choices: tuple[str, ...] | None = None) -> str:
        value = self._take(name, default, default is None)
        if not isinstance(value, str):
            raise self.error(name, f"expected a string, got {_type_name(value)}")
        if choices is not None and value not in choices:
            raise self.error(name, f"expected one of {', '.join(choices)}, got {value!r}")
        return value

    def boolean(self, name: str, default: bool | None = None) -> bool:
        value = self._take(name, default, default is None)
        if not isinstance(value, bool):
            raise self.error(name, f"expected true or false, got {_type_name(value)}")
        return value

    def number(
        self,
        name: str,
        default: float | None = None,
        *,
        min_value: float | None = None,
        max_value: float | None = None,
        positive: bool = False,
    ) -> float:
        value = self._take(name, default, default is None)
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise self.error(name, f"expected a finite number, got {_type_name(value)}")
        if positive and value <= 0:
            raise self.error(name, f"expected a positive number, got {value}")
        if min_value is not None and value < min_value:
            raise self.error(name, f"expected a number >= {min_value}, got {value}")
        if max_value is not None and value > max_value:
            raise self.error(name, f"expected a number <= {max_value}, got {value}")
        return float(value)

    def integer(
        self,
        name: str,
        default: int | None = None,
        *,
        min_value: int | None = None,
        max_value: int | None = None,
    ) -> int:
        value = self._take(name, default, default is None)
        if isinstance(value, bool) or not isinstance(value, int):
            raise self.error(name, f"expected an integer, got {_type_name(value)}")
        if min_value is not None and value < min_value:
            raise self.error(name, f"expected an integer >= {min_value}, got {value}")
        if max_value is not None and value > max_value:
            raise self.error(name, f"expected an integer <= {max_value}, got {value}")
        return int(value)

    def vector(self, name: str, length: int | None = None, default: list[float] | None = None) -> np.ndarray:
        """A list of finite numbers, shape (length,)."""
        value = self._take(name, default, default is None)
        what = f"{length} numbers" if length is not None else "a list of numbers"
        if not isinstance(value, list) or not all(_is_finite_number(v) for v in value):
            raise self.error(name, f"expected {what}, got {_type_name(value)}")
        if length is not None and len(value) != length:
            raise self.error(name, f"expected {what}, got {len(value)}")
        return np.asarray(value, dtype=float)

    def matrix(
        self,
        name: str,
        rows: int | None,
        cols: int,
        default: list[list[float]] | None = None,
        *,
        min_rows: int = 1,
    ) -> np.ndarray:
        """A list of rows of ``cols`` finite numbers, shape (rows, cols). ``rows=None``: any count >= min_rows."""
        value = self._take(name, default, default is None)
        row_word = f"{rows} rows" if rows is not None else f"at least {min_rows} rows"
        expected = f"expected {row_word} of {cols} numbers"
        if not isinstance(value, list):
            raise self.error(name, f"{expected}, got {_type_name(value)}")
        if (rows is not None and len(value) != rows) or len(value) < min_rows:
            raise self.error(name, f"{expected}, got {len(value)}")
        for i, row in enumerate(value):
            if not isinstance(row, list) or len(row) != cols or not all(_is_finite_number(v) for v in row):
                raise self.error(
                    name,
                    f"{expected}, row {i} is {_type_name(row)}"
                    + (
                        ""
                        if not isinstance(row, list)
                        else " (not all finite numbers)"
                        if len(row) == cols
                        else ""
                    ),
                )
        return np.asarray(value, dtype=float).reshape(len(value), cols)

    def section(self, name: str, *, required: bool = False) -> Section:
        value = self._take(name, {} if not required else None, required)
        if not isinstance(value, dict):
            raise self.error(name, f"expected a table, got {_type_name(value)}")
        return Section(value, source=self.source, path=self.key(name))

    def sections(self, name: str) -> Iterator[Section]:
        """An array of tables (``[[name]]``)."""
        value = self._take(name, [], False)
        if not isinstance(value, list) or not all(isinstance(v, dict) for v in value):
            raise self.error(name, f"expected an array of tables, got {_type_name(value)}")
        for i, item in enumerate(value):
            yield Section(item, source=self.source, path=f"{self.key(name)}[{i}]")

    def raw(self, name: str, default: Any = None) -> Any:
        return self._take(name, default, False)

    def finish(self) -> None:
        """Reject every key no getter took."""
        unknown = sorted(set(self.data) - self._used)
        if unknown:
            raise self.error(
                unknown[0], f"unknown key (known here: {', '.join(sorted(self._used)) or 'none'})"
            )


def _is_finite_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
