"""Robot demonstrations: embodiments (TOML), MuJoCo forward kinematics, the robot store.

    >>> from simdex.robot import Embodiment, RobotStore
    >>> emb = Embodiment.load("g1_inspire")                                    # doctest: +SKIP
    >>> store = RobotStore.import_dataset("g1_inspire_pick_bottle", emb, "out/robot")  # +SKIP
    >>> check_embodiment("g1_inspire", dataset="g1_inspire_pick_bottle").ok   # doctest: +SKIP
    >>> scaffold_embodiment("leap_hand_right.urdf", out="leap.toml").todos   # doctest: +SKIP
"""

from simdex.robot.check import check_embodiment
from simdex.robot.embodiment import Embodiment, builtin_names
from simdex.robot.kinematics import ForwardKinematics
from simdex.robot.scaffold import scaffold_embodiment
from simdex.robot.store import RobotStore

__all__ = ["Embodiment", "ForwardKinematics", "RobotStore", "builtin_names", "check_embodiment",
           "scaffold_embodiment"]
