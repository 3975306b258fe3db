"""jointfree — joint-free visual servoing of parallel robots.

Public API (kept stable for code outside the project)::

    from jointfree import load_robot
    robot = load_robot("gough_stewart")      # or a path to a robot TOML file
    q = robot.ikm(T)                          # (n_legs,)
    T = robot.fkm(q, T_guess)                 # (4, 4)
    D = robot.dinv(T)                         # (n_legs, dof)
"""

from jointfree.errors import ConfigError, JointfreeError, KinematicsError
from jointfree.robots import load_robot

__all__ = ["ConfigError", "JointfreeError", "KinematicsError", "load_robot"]
__version__ = "0.1.0"
