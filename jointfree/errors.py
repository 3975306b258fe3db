"""The project's small exception tree.

Every error a user can cause or meet derives from :class:`JointfreeError`; the CLI turns it into one
clear line on stderr and a non-zero exit code, never a traceback. Callers that want to react to one
kind (a drive fault, a lost edge) catch the subclass.
"""

from __future__ import annotations


class JointfreeError(Exception):
    """Base of every error the project raises on purpose."""


class ConfigError(JointfreeError):
    """A configuration file (or option) is wrong. The message names the file, the key path and what was expected."""

    def __init__(self, source: str, key: str, problem: str) -> None:
        self.source = source
        self.key = key
        self.problem = problem
        where = f"{source}: {key}" if key else source
        super().__init__(f"{where}: {problem}")


class KinematicsError(JointfreeError):
    """A kinematic model cannot answer: FK did not converge, a pose is outside the workspace, a singularity."""


class DriveFault(JointfreeError):
    """A drive reported a fault (CiA 402 fault state, EMCY, Modbus fault register) or refused a command."""


class BusTimeout(JointfreeError):
    """A bus transaction (SDO, Modbus request, heartbeat) did not complete in time."""


class BusError(JointfreeError):
    """The bus itself failed: interface error, bus-off, malformed traffic."""


class TrackingLost(JointfreeError):
    """Vision lost a feature (an edge, a pattern) it needs."""


class CameraError(JointfreeError):
    """A camera could not be opened or delivered no frame in time."""


class CalibrationError(JointfreeError):
    """A calibration data set is ill-posed (rank deficient, badly conditioned) or a solve failed."""


class DataError(JointfreeError):
    """Recorded data (a CSV, a session folder, a trace) is malformed. The message names the file and the row/column."""


class SafetyStop(JointfreeError):
    """The supervisor stopped the loop. ``reason`` is a short machine-readable word, the message says why."""

    def __init__(self, reason: str, message: str) -> None:
        self.reason = reason
        super().__init__(message)
