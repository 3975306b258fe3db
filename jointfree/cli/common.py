"""Small helpers every command shares: parsing number lists, printing JSON or rich tables."""

from __future__ import annotations

import json
import math
import sys
from typing import Any

import numpy as np

from jointfree.errors import ConfigError


def parse_floats(text: str, option: str, count: int | None = None) -> np.ndarray:
    """``"1,2,3"`` → array; a clear error names the option when it is not ``count`` finite numbers."""
    try:
        values = [float(v) for v in text.split(",") if v.strip() != ""]
    except ValueError:
        raise ConfigError("command line", option, f"expected comma-separated numbers, got {text!r}") from None
    if not all(math.isfinite(v) for v in values):
        raise ConfigError("command line", option, f"expected finite numbers, got {text!r}")
    if count is not None and len(values) != count:
        raise ConfigError("command line", option, f"expected {count} numbers, got {len(values)} ({text!r})")
    return np.asarray(values, dtype=float)


def to_jsonable(obj: Any) -> Any:
    """Plain-JSON copy (numpy → lists, non-finite floats → null); one definition, the session writer's."""
    from jointfree.control.session import jsonable

    return jsonable(obj)


def print_json(obj: Any) -> None:
    sys.stdout.write(json.dumps(to_jsonable(obj), indent=2) + "\n")
    sys.stdout.flush()
