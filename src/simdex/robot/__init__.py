"""Robot demonstrations: embodiments (TOML), MuJoCo forward kinematics, the robot store.

    >>> from simdex.robot import Embodiment, RobotStore
    >>> emb = Embodiment.load("g1_inspire")                                    # doctest: +SKIP
    >>> store = RobotStore.import_dataset("g1_inspire_pick_bottle", emb, "out/robot")  # +SKIP
"""

from simdex.robot.embodiment import Embodiment, builtin_names
from simdex.robot.kinematics import ForwardKinematics
from simdex.robot.store import RobotStore

__all__ = ["Embodiment", "ForwardKinematics", "RobotStore", "builtin_names"]
