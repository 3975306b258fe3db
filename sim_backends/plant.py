"""The simulated robot: true joints that integrate the actuators' real velocities, hard stops, true pose.

The plant is the simulator's ground truth. Each fixed step (1 kHz by default) it takes the velocities
the drives demand (joint SI units, one per actuator), passes them through the actuator
:mod:`~jointfree.sim_backends.effects` and integrates the true joint positions. Legs stop hard at their
limits (a :class:`StopHit` is reported when one arrives there); the true pose follows by FK of the
TRUE geometry, which may differ from the nominal robot config (a truth perturbation, see
:func:`truth_robot`), warm-started from the last pose.

Nothing here is seen by the controller: only the simulated camera (through the true pose) and the
tests read it. The plant does not own time: :class:`jointfree.sim_backends.hil.HilWorld` steps it in
lock-step with its virtual clock (or the wall clock for live runs); ``plant.t_s`` counts its steps.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from jointfree.control.kinematics.base import ParallelRobot
from jointfree.errors import ConfigError, KinematicsError
from jointfree.sim_backends.effects import DEFAULT_DT_S, ActuatorEffects, EffectSpec

REAL_DATA_DIR = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "real"
HEXAPOD_GEOMETRY_JSON = REAL_DATA_DIR / "hexapod_geometry.json"


@dataclass(frozen=True)
class StopHit:
    """A leg arriving at its hard stop.

    Attributes:
        t_s: plant time at the end of the step where it arrived, s.
        actuator: 1-based actuator number.
        side: ``"lower"`` or ``"upper"``.
        speed: the joint speed it arrived with (mean over the step before the stop cut it), m/s or rad/s.
    """

    t_s: float
    actuator: int
    side: str
    speed: float


def truth_robot(
    robot: ParallelRobot, truth: str | Path | ParallelRobot | None
) -> tuple[ParallelRobot, np.ndarray | None]:
    """The TRUE geometry for a nominal ``robot``, and the true home joint values if the truth gives them.

    ``truth``:
      - ``None`` or ``"nominal"``: the nominal robot itself.
      - ``"real"``: the hexapod's "real" joint centres of ``../shared/data/real/hexapod_geometry.json``
        (mm → m) and its real home leg lengths ``lo_real``; only for the robot built from that file's
        nominal geometry (checked).
      - a path to a robot TOML of the same kind and leg count (a custom truth).
      - a :class:`ParallelRobot` instance.

    Raises ConfigError naming the problem.
    """
    if truth is None or (isinstance(truth, str) and truth == "nominal"):
        return robot, None
    if isinstance(truth, ParallelRobot):
        _check_same_shape(robot, truth, "truth")
        return truth, None
    if isinstance(truth, str) and truth == "real":
        return _real_hexapod(robot)
    from jointfree.robots import load_robot

    other = load_robot(truth)
    _check_same_shape(robot, other, str(truth))
    return other, None


def _check_same_shape(robot: ParallelRobot, other: ParallelRobot, source: str) -> None:
    if other.kind != robot.kind or other.n_legs != robot.n_legs or other.twist_axes != robot.twist_axes:
        raise ConfigError(
            source,
            "",
            f"truth robot ({other.kind}, {other.n_legs} legs) does not match {robot.name} "
            f"({robot.kind}, {robot.n_legs} legs)",
        )


def _real_hexapod(robot: ParallelRobot) -> tuple[ParallelRobot, np.ndarray]:
    path = HEXAPOD_GEOMETRY_JSON
    if not path.is_file():
        raise ConfigError(
            str(path), "", "truth 'real' needs ../shared/data/real/hexapod_geometry.json: not found"
        )
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
        u_nom = np.asarray(data["u_nom"], float).T / 1000.0
        s_nom = np.asarray(data["s_nom"], float).T / 1000.0
        u_real = np.asarray(data["u_real"], float).T / 1000.0
        s_real = np.asarray(data["s_real"], float).T / 1000.0
        lo_real = np.asarray(data["lo_real"], float) / 1000.0
    except (KeyError, ValueError, TypeError) as exc:
        raise ConfigError(str(path), "", f"not the expected hexapod geometry: {exc}") from None
    A = getattr(robot, "base_joints_m", None)
    B = getattr(robot, "platform_joints_m", None)
    with_joints = getattr(robot, "with_joints", None)
    if (
        A is None
        or B is None
        or with_joints is None
        or np.shape(A) != u_nom.shape
        or np.max(np.abs(A - u_nom)) > 1e-6
        or np.max(np.abs(B - s_nom)) > 1e-6
    ):
        raise ConfigError(
            str(path),
            "u_nom",
            f"truth 'real' exists only for the hexapod built from this file's nominal geometry, not {robot.name}",
        )
    return with_joints(u_real, s_real), lo_real


class Plant:
    """True joints, hard stops and true pose of one robot.

    Args:
        robot: the nominal model (its joint limits are the hard stops).
        truth: the true geometry, see :func:`truth_robot` (default: the nominal one).
        effects: actuator effects (see :mod:`jointfree.sim_backends.effects`).
        dt_s: the fixed step, s (1 kHz default).
        q0: initial true joint positions (n,), m or rad. Default: the truth's own home joint values if
            it has them (``"real"``: ``lo_real``), else the nominal home's joint values.
        start_s: plant time at construction, s.

    Deterministic: the same inputs give the same run (there is no randomness in the plant).
    """

    def __init__(
        self,
        robot: ParallelRobot,
        *,
        truth: str | Path | ParallelRobot | None = None,
        effects: Sequence[EffectSpec] = (),
        dt_s: float = DEFAULT_DT_S,
        q0: np.ndarray | None = None,
        start_s: float = 0.0,
    ) -> None:
        self.robot = robot
        self.truth, q_home_truth = truth_robot(robot, truth)
        self.n = robot.n_legs
        self.dt_s = float(dt_s)
        self.effects = ActuatorEffects(list(effects), self.n, self.dt_s)
        self.limits = np.asarray(robot.joint_limits, dtype=float).reshape(self.n, 2)
        if q0 is not None:
            q_start = np.asarray(q0, dtype=float).reshape(self.n)
        elif q_home_truth is not None:
            q_start = q_home_truth
        else:
            q_start = robot.ikm(robot.home_T)
        if np.any(q_start < self.limits[:, 0]) or np.any(q_start > self.limits[:, 1]):
            raise KinematicsError(
                f"{robot.name}: initial joints {np.round(q_start, 5).tolist()} outside the hard stops "
                f"{self.limits.tolist()}"
            )
        self.q0 = q_start.copy()
        self._q = q_start.copy()
        self._qdot = np.zeros(self.n)
        self._steps = 0
        self._start_s = float(start_s)
        self.at_stop = np.zeros(self.n, dtype=int)
        """Per joint: −1 held at the lower stop, +1 at the upper stop, 0 free."""
        self.stop_hits: list[StopHit] = []
        """Every arrival at a stop since construction, in order."""
        self._pose = self.truth.fkm(self._q, robot.home_T)
        self._pose_valid = True

    # -- state --------------------------------------------------------------------------------------
    @property
    def t_s(self) -> float:
        """Plant time, s (start + steps · dt, no accumulated rounding)."""
        return self._start_s + self._steps * self.dt_s

    @property
    def q(self) -> np.ndarray:
        """True joint positions (n,), m or rad (a copy)."""
        return self._q.copy()

    @property
    def qdot(self) -> np.ndarray:
        """True mean joint velocities over the last step (n,), m/s or rad/s (a copy)."""
        return self._qdot.copy()

    @property
    def motor_q(self) -> np.ndarray:
        """Motor-side joint coordinate (n,), before backlash: what a motor encoder would see, m or rad."""
        return self.q0 + self.effects.motor_m

    def true_pose(self) -> np.ndarray:
        """base_T_platform (4, 4) of the TRUE geometry at the true joints; FK warm-started from the last one.

        Computed lazily (the camera asks at its frame rate, the plant steps at 1 kHz).
        """
        if not self._pose_valid:
            self._pose = self.truth.fkm(self._q, self._pose)
            self._pose_valid = True
        return self._pose.copy()

    # -- stepping -------------------------------------------------------------------------------------
    def step(self, qdot_cmd: np.ndarray) -> list[StopHit]:
        """One fixed step with the drives' demanded joint velocities (n,) SI. Returns new stop arrivals."""
        v = self.effects.step(np.asarray(qdot_cmd, dtype=float).reshape(self.n))
        q_free = self._q + v * self.dt_s
        lo, hi = self.limits[:, 0], self.limits[:, 1]
        q_new = np.clip(q_free, lo, hi)
        held = q_new != q_free
        self._steps += 1
        hits: list[StopHit] = []
        if np.any(held):
            self.effects.hold_joint(held, q_new - self.q0)
            for j in np.flatnonzero(held):
                side = -1 if q_free[j] < lo[j] else 1
                if self.at_stop[j] != side:
                    hits.append(
                        StopHit(self.t_s, int(j) + 1, "lower" if side < 0 else "upper", abs(float(v[j])))
                    )
                self.at_stop[j] = side
        # A joint leaves its stop as soon as it moves away from it.
        free = ~held & (q_new > lo) & (q_new < hi)
        self.at_stop[free] = 0
        self._qdot = (q_new - self._q) / self.dt_s
        if np.any(q_new != self._q):
            self._pose_valid = False
        self._q = q_new
        self.stop_hits.extend(hits)
        return hits

    def step_many(self, qdot_cmd: np.ndarray, k: int) -> int:
        """Up to ``k`` steps with demanded velocities (n,) held or (k, n) one per step, SI, in one call.

        Only free motion is batched: it stops just before the first step in which a joint would reach
        past a hard stop (that step is left to :meth:`step`, which reports the arrival), and takes no
        step while a joint is held at a stop. Returns how many steps it took (0…k); the state after
        them is that of as many :meth:`step` calls (joint motion equal to rounding).
        """
        if k <= 0 or np.any(self.at_stop):
            return 0
        c = np.asarray(qdot_cmd, dtype=float)
        c = np.broadcast_to(c.reshape(self.n), (k, self.n)) if c.ndim == 1 else c.reshape(k, self.n)
        saved = self.effects.snapshot()
        v = self.effects.step_many(c, k)
        q = np.add.accumulate(np.vstack([self._q[None, :], v * self.dt_s]), axis=0)  # as k single steps
        lo, hi = self.limits[:, 0], self.limits[:, 1]
        out = np.any((q[1:] < lo) | (q[1:] > hi), axis=1)
        if np.any(out):
            j = int(np.argmax(out))  # steps before the first one that hits a stop
            self.effects.restore(saved)
            if j == 0:
                return 0
            v = self.effects.step_many(c[:j], j)
            q = np.add.accumulate(np.vstack([self._q[None, :], v * self.dt_s]), axis=0)
            k = j
        self._steps += k
        self._qdot = (q[k] - q[k - 1]) / self.dt_s
        if np.any(q[k] != self._q):
            self._pose_valid = False
        self._q = q[k].copy()
        return k

    def run(self, qdot_cmd: np.ndarray, duration_s: float) -> list[StopHit]:
        """Hold ``qdot_cmd`` (n,) for ``duration_s`` (rounded to whole steps). Returns the stop arrivals."""
        hits: list[StopHit] = []
        for _ in range(round(duration_s / self.dt_s)):
            hits.extend(self.step(qdot_cmd))
        return hits
