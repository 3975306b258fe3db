"""Loading robot configs into kinematic models: ``load_robot("gough_stewart")`` or ``load_robot("x.toml")``.

A robot file has the keys ``name``, ``kind``, ``planar`` (optional), ``[geometry]`` (read by the kind's
module), ``[home]`` (optional ``pose``), and optional sections owned by other parts of the project
(``[camera]`` — the simulated camera's placement, ``[control]`` — limits of the loop). Those are kept
as raw tables in ``robot.sections`` and validated by their owner before anything moves. Any other key
is an error.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from pathlib import Path
from typing import Any

from jointfree.config import Section, load_toml, resolve_config
from jointfree.control.kinematics.base import ParallelRobot
from jointfree.errors import ConfigError

# kind → (module, builder). Imported lazily so one family's problem breaks only that family.
KINDS: dict[str, tuple[str, str]] = {
    "gough_stewart": ("jointfree.control.kinematics.distance_leg", "from_config"),
    "distance_legs": ("jointfree.control.kinematics.distance_leg", "from_config"),
    "par4": ("jointfree.control.kinematics.par4", "from_config"),
    "five_bar": ("jointfree.control.kinematics.five_bar", "from_config"),
    "prrrp": ("jointfree.control.kinematics.prrrp", "from_config"),
}

# Sections other parts of the project own; kept raw here and validated by their owner.
OWNED_SECTIONS = ("camera", "control", "drives")


def robot_from_section(root: Section) -> ParallelRobot:
    """Build a robot from a parsed root section; raises ConfigError naming file and key."""
    name = root.string("name")
    kind = root.string("kind", choices=tuple(KINDS))
    module_name, builder_name = KINDS[kind]
    try:
        module = importlib.import_module(module_name)
    except ImportError as exc:  # pragma: no cover - a family not built yet
        raise root.error("kind", f"robot kind {kind!r} is not available ({exc})") from None
    builder: Callable[[Section, str, str], ParallelRobot] = getattr(module, builder_name)
    robot = builder(root, name, kind)
    sections: dict[str, dict[str, Any]] = {}
    for sec in OWNED_SECTIONS:
        if root.has(sec):
            sections[sec] = root.section(sec).data
    root.finish()
    robot.sections = sections
    return robot


def load_robot(name_or_path: str | Path) -> ParallelRobot:
    """A shipped robot name (``configs/robots/<name>.toml``) or a path to a robot TOML file.

    Returns the kinematic model (``ikm``, ``fkm``, ``dinv``, ``n_legs``, ``dof``…). Raises
    :class:`jointfree.errors.ConfigError` naming the file, the key path and what was expected.
    """
    path = resolve_config(name_or_path, "robots")
    root = load_toml(path)
    try:
        return robot_from_section(root)
    except ConfigError:
        raise
    except (ValueError, TypeError) as exc:  # a family's builder met something it did not expect
        raise ConfigError(str(path), "", f"invalid robot: {exc}") from None
