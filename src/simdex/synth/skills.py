"""Hand model and the library of labelled bimanual skills behind :mod:`simdex.synth.egodex`.

Coordinates
-----------
Skills are written for a *right* dominant hand in **role coordinates**: the hip's body frame
(+Y up, +Z forward) with +X pointing *inward*, toward the body's midline. The support hand is
written the same way, as if it were a right hand too; the generator mirrors it onto the left
side (and mirrors the whole episode when the operator is left-handed). So a symmetric bimanual
motion has identical dominant and support keyframes.

A hand's physical frame is ``P = [f, n, f × n]`` with ``f`` the finger direction (wrist to
middle knuckle) and ``n`` the palm normal (the side the fingers curl toward). EgoDex wrist
frames follow from it: left ``R = P``, right ``R = P · diag(−1, −1, 1)`` (egodex-format.md).

Hand geometry is given in the **left** wrist's local frame (+X to the fingers, +Y palm side,
index side −Z), from the measured table in egodex-format.md: wrist to middle knuckle 8.7 cm,
relaxed middle fingertip about 14–15 cm from the wrist. Each finger is a planar chain of three
phalanges that flex by the same angle at every joint, so bone lengths never change.

Motion
------
Each skill is a list of keyframes ``(phase, dominant, support)``; a hand keyframe is
``(position offset (3,) m, rotation vector (3,) rad in role coordinates, closure)``, closure
being one value or five (thumb … little) in [0, 1]: 0 the open hand, 1 the skill's grip.
The first and last keyframes are the rest pose, so executions can be chained.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

FINGERS4 = ("index", "middle", "ring", "little")
REST = 0.3
"""Closure of a relaxed hand between actions."""

# Left-wrist-local geometry in metres at hand scale 1 (egodex-format.md, measured table).
KNUCKLES = np.array([(0.088, -0.001, -0.028), (0.087, -0.002, -0.008),
                     (0.083, 0.000, 0.011), (0.078, 0.002, 0.030)])
"""(4, 3) index, middle, ring, little knuckles."""
THUMB_KNUCKLE = np.array([0.021, 0.009, -0.022])
PHALANGES = np.array([(0.040, 0.024, 0.019), (0.044, 0.027, 0.020),
                      (0.041, 0.026, 0.019), (0.032, 0.019, 0.017)])
"""(4, 3) proximal, intermediate, distal lengths of index … little."""
TIP_Z = np.array([-0.016, 0.004, 0.022, 0.038])
"""Fingertip z (spread) of index … little; the chain moves from knuckle z to it."""
OPEN_THETA = 0.08
OPEN_THUMB = np.array([0.085, 0.030, -0.075])


def finger_tips(theta: np.ndarray, scale: float | np.ndarray = 1.0) -> np.ndarray:
    """Fingertips of index … little for per-joint flexion angles.

    Parameters
    ----------
    theta : float array of shape (..., 4), radians per joint (0 straight)
    scale : hand size factor

    Returns
    -------
    float64 array of shape (..., 4, 3), left-wrist-local metres
    """
    k = np.arange(1, 4)
    ang = theta[..., None] * k                                       # (..., 4, 3)
    x = (PHALANGES * np.cos(ang)).sum(-1)
    y = (PHALANGES * np.sin(ang)).sum(-1)
    out = np.empty(theta.shape + (3,))
    out[..., 0] = KNUCKLES[:, 0] + x
    out[..., 1] = KNUCKLES[:, 1] + y
    out[..., 2] = np.broadcast_to(TIP_Z, theta.shape)
    return out * np.asarray(scale)[..., None, None]


def _grip(theta: tuple[float, float, float, float], thumb: tuple[float, float, float] | None = None,
          thumb_to: tuple[int, ...] = (), offset: tuple[float, float, float] = (0, 0, 0)):
    th = np.array(theta)
    if thumb is None:  # the thumb pad meets the named fingertips
        tips = finger_tips(th)
        thumb = tuple(tips[list(thumb_to)].mean(0) + np.array(offset))
    return th, np.array(thumb)


GRIPS: dict[str, tuple[np.ndarray, np.ndarray]] = {
    # name: (flexion per joint of index … little (4,), thumb tip (3,)), left-local, scale 1
    "pinch": _grip((0.55, 0.75, 0.85, 0.9), thumb_to=(0,), offset=(-0.004, 0.008, -0.010)),
    "tripod": _grip((0.6, 0.6, 1.0, 1.1), thumb_to=(0, 1), offset=(-0.006, 0.010, -0.012)),
    "power": _grip((1.1, 1.15, 1.15, 1.2), thumb=(0.075, 0.075, -0.010)),
    "flat": _grip((0.03, 0.03, 0.03, 0.03), thumb=(0.100, 0.012, -0.045)),
    "key": _grip((1.2, 1.3, 1.35, 1.4), thumb=(0.112, 0.040, -0.040)),
    "flick": _grip((1.3, 1.0, 1.05, 1.1), thumb=(0.105, 0.060, -0.030)),
    "trigger": _grip((1.0, 1.25, 1.3, 1.35), thumb=(0.078, 0.070, -0.020)),
}


def grip_pose(grip: str, closure: np.ndarray, scale: float) -> tuple[np.ndarray, np.ndarray]:
    """Fingertips for closures between the open hand (0) and ``grip`` (1).

    Parameters
    ----------
    grip : a key of :data:`GRIPS`
    closure : float array of shape (n, 5), thumb … little
    scale : hand size factor

    Returns
    -------
    tips : float64 (n, 5, 3) left-wrist-local fingertips, thumb … little
    flex : float64 (n, 5) curl angle of each fingertip's frame about local +Z (radians)
    """
    theta_c, thumb_c = GRIPS[grip]
    theta = OPEN_THETA + closure[:, 1:] * (theta_c - OPEN_THETA)        # (n, 4)
    tips = np.empty((len(closure), 5, 3))
    tips[:, 1:] = finger_tips(theta, scale)
    tips[:, 0] = (OPEN_THUMB + closure[:, :1] * (thumb_c - OPEN_THUMB)) * scale
    flex = np.concatenate([0.9 * closure[:, :1], 3 * theta], axis=1)
    return tips, flex


# ---------------------------------------------------------------------------------------------
# Skills.

Z3 = (0.0, 0.0, 0.0)
HandKey = tuple[tuple[float, float, float], tuple[float, float, float], float | tuple[float, ...]]


def h(pos=Z3, rot=Z3, c: float | tuple[float, ...] = REST) -> HandKey:
    """One hand's keyframe: position offset (m), rotation vector (rad), closure."""
    return (pos, rot, c)


NEUTRAL = ((0.2, 0.1, 0.97), (0.75, -0.65, 0.0))
"""Default (finger direction, palm normal), role coordinates: fingers forward, palm in and down."""
PALM_DOWN = ((0.1, 0.0, 1.0), (0.0, -1.0, 0.0))
PALM_IN = ((0.2, 0.0, 1.0), (1.0, 0.0, -0.2))
PALM_FORWARD = ((0.1, 1.0, 0.0), (0.0, 0.0, 1.0))


@dataclass(frozen=True)
class Skill:
    """A labelled bimanual skill.

    Attributes
    ----------
    name : the ``task`` attribute
    duration : seconds of one execution at speed 1
    grips : (dominant, support) keys of :data:`GRIPS`
    orient : (dominant, support) base (finger direction, palm normal) in role coordinates
    keys : keyframes ``(phase, dominant, support)``; phases from 0 to 1, rest pose at both ends
    llm_type : "reset", or "reversible" (``which_llm_description`` '2' plays it backwards)
    templates : (llm_description, llm_description2) with ``{obj}`` and ``{surface}`` fields;
        llm_description2 is "None" for reset skills
    objects : object names for the templates and ``llm_objects``
    verbs : ``llm_verbs``
    """

    name: str
    duration: float
    grips: tuple[str, str]
    orient: tuple[tuple, tuple]
    keys: tuple[tuple[float, HandKey, HandKey], ...]
    llm_type: str
    templates: tuple[tuple[str, str], ...]
    objects: tuple[str, ...]
    verbs: tuple[str, ...]

    def table(self) -> tuple[np.ndarray, np.ndarray]:
        """Keyframes as arrays: phases (k,) and values (k, 2, 11) [support, dominant] of
        position (3), rotation vector (3) and closure (5)."""
        phases = np.array([k[0] for k in self.keys])
        vals = np.zeros((len(self.keys), 2, 11))
        for i, (_, dom, sup) in enumerate(self.keys):
            for r, (pos, rot, c) in enumerate((sup, dom)):
                vals[i, r, :3], vals[i, r, 3:6], vals[i, r, 6:] = pos, rot, c
        return phases, vals


def _skill(name, duration, grips, orient, keys, llm_type, templates, objects, verbs) -> Skill:
    rest = (0.0, h(), h())
    keys = tuple([rest] + [(p, d, s) for p, d, *rest_s in keys for s in (rest_s or [h()])]
                 + [(1.0, h(), h())])
    return Skill(name, duration, grips, orient, keys, llm_type, tuple(templates), tuple(objects),
                 tuple(verbs))


# Named keyframe positions (m) and rotations (rad), role coordinates.
REACH, LIFT, TILT = (0.04, -0.10, 0.12), (0.04, 0.03, 0.10), (0.3, 0.0, 0.0)
SIDE = (0.05, -0.05, 0.15)
KNOB, TURN = (0.03, -0.03, 0.10), (0.0, 0.0, -0.9)
FLICK = (0.0, -0.05, 0.10)
JUG, SPOUT = (0.03, -0.02, 0.10), (0.10, 0.10, 0.12)
PICK, PLACE = (-0.05, -0.10, 0.15), (0.22, -0.10, 0.15)
AIM, READY = (0.02, 0.05, 0.12), (1, 0.3, 1, 1, 1)
LID, UNSCREW = (0.12, 0.06, 0.04), (0.0, -1.0, 0.0)
EDGE = (0.06, -0.06, 0.18)
MEET, MEET_S = (0.15, 0.05, 0.08), (0.13, 0.05, 0.08)
SIDES2, UP2 = (0.06, -0.06, 0.10), (0.07, 0.12, 0.10)
C1 = 1.0
HOLD_S = h((-0.02, -0.04, 0.05), Z3, C1)
BOX_S = h((0.02, -0.02, 0.06), Z3, 0.5)

SKILLS: dict[str, Skill] = {s.name: s for s in [
    _skill("pinch_grasp", 3.4, ("pinch", "pinch"), (NEUTRAL, NEUTRAL), [
        (0.25, h(REACH, TILT, 0.1)), (0.38, h(REACH, TILT, C1)), (0.58, h(LIFT, (0.1, 0, 0), C1)),
        (0.72, h(REACH, TILT, C1)), (0.80, h(REACH, TILT, 0.1))],
        "reset", [("Pick up the {obj} between thumb and index finger and set it back down.", ""),
                  ("Pinch the {obj} on the {surface}, lift it and put it down again.", ""),
                  ("Lift the small {obj} off the {surface} with a precision pinch.", "")],
        ["bead", "coin", "paper clip", "grape"], ["pinch", "lift"]),
    _skill("power_grasp", 3.4, ("power", "power"), (PALM_IN, NEUTRAL), [
        (0.25, h(SIDE, Z3, 0.0)), (0.38, h(SIDE, Z3, C1)), (0.58, h((0.05, 0.10, 0.10), Z3, C1)),
        (0.72, h(SIDE, Z3, C1)), (0.80, h(SIDE, Z3, 0.0))],
        "reset", [("Grab the {obj} with the whole hand, lift it and put it back.", ""),
                  ("Wrap your hand around the {obj} on the {surface} and raise it.", ""),
                  ("Firmly grasp the {obj} and lift it off the {surface}.", "")],
        ["bottle", "mug", "can", "flashlight"], ["grasp", "lift"]),
    _skill("twist", 3.0, ("tripod", "pinch"), (NEUTRAL, NEUTRAL), [
        (0.15, h(KNOB, Z3, C1)), (0.33, h(KNOB, TURN, C1)), (0.40, h(KNOB, TURN, 0.2)),
        (0.52, h(KNOB, Z3, 0.2)), (0.58, h(KNOB, Z3, C1)), (0.76, h(KNOB, TURN, C1)),
        (0.83, h(KNOB, TURN, 0.2))],
        "reversible", [("Twist the {obj} clockwise to tighten it.",
                        "Twist the {obj} counterclockwise to loosen it."),
                       ("Turn the {obj} on the {surface} to the right.",
                        "Turn the {obj} on the {surface} to the left.")],
        ["knob", "dial", "bottle cap", "valve"], ["twist", "untwist"]),
    _skill("flick", 1.8, ("flick", "pinch"), (NEUTRAL, NEUTRAL), [
        (0.25, h(FLICK, (0.2, 0, 0), C1)), (0.48, h(FLICK, (0.2, 0, 0), C1)),
        (0.56, h(FLICK, (0.45, 0, 0), (1, 0, 1, 1, 1))),
        (0.80, h((0.0, -0.04, 0.09), (0.4, 0, 0), (0.6, 0, 0.6, 0.6, 0.6)))],
        "reset", [("Flick the {obj} across the {surface} with your index finger.", ""),
                  ("Snap your finger to flick the {obj} away.", ""),
                  ("Give the {obj} a quick flick with the index finger.", "")],
        ["paper ball", "bottle cap", "coin", "marble"], ["flick"]),
    _skill("pour", 4.0, ("power", "power"), (PALM_IN, PALM_IN), [
        (0.12, h(JUG, Z3, C1), HOLD_S), (0.28, h(SPOUT, Z3, C1), HOLD_S),
        (0.46, h(SPOUT, (0, 0, 1.4), C1), HOLD_S), (0.56, h(SPOUT, (0, 0, 1.4), C1), HOLD_S),
        (0.72, h(SPOUT, Z3, C1), HOLD_S), (0.82, h(JUG, Z3, C1), HOLD_S), (0.87, h(JUG, Z3, 0.0))],
        "reset", [("Pour water from the {obj} into the cup held in the other hand.", ""),
                  ("Tilt the {obj} to pour its contents into the cup.", ""),
                  ("Lift the {obj} and pour into the cup on the {surface}.", "")],
        ["bottle", "pitcher", "kettle", "carton"], ["pour"]),
    _skill("wipe", 3.4, ("flat", "flat"), (PALM_DOWN, PALM_DOWN), [
        (p, h((x, -0.12, 0.12 + x / 5), Z3, C1), h((0, -0.08, 0), Z3, 0.5))
        for p, x in ((0.15, 0.0), (0.28, 0.08), (0.41, -0.08), (0.54, 0.08), (0.67, -0.08),
                     (0.80, 0.0))],
        "reset", [("Wipe the {surface} with the {obj} using side-to-side strokes.", ""),
                  ("Clean the {surface} by wiping it with the {obj}.", ""),
                  ("Scrub the {surface} back and forth with the {obj}.", "")],
        ["cloth", "sponge", "paper towel", "rag"], ["wipe"]),
    _skill("pick_and_place", 4.0, ("tripod", "pinch"), (NEUTRAL, NEUTRAL), [
        (0.20, h(PICK, TILT, 0.0)), (0.30, h(PICK, TILT, C1)), (0.45, h((0.05, 0.0, 0.15), Z3, C1)),
        (0.65, h(PLACE, (0.3, 0.3, 0), C1)), (0.75, h(PLACE, (0.3, 0.3, 0), 0.0)),
        (0.88, h((0.10, -0.02, 0.08), Z3, REST))],
        "reset", [("Pick up the {obj} and place it on the other side of the {surface}.", ""),
                  ("Move the {obj} from the right to the left of the {surface}.", ""),
                  ("Grab the {obj} and put it down next to you.", "")],
        ["block", "apple", "stapler", "toy car"], ["pick", "place"]),
    _skill("insert", 3.5, ("pinch", "power"), (NEUTRAL, PALM_IN), [
        (0.12, h((0.02, -0.02, 0.08), Z3, C1), HOLD_S),
        (0.40, h((0.12, -0.02, 0.10), (0, -0.3, 0), C1), HOLD_S),
        (0.50, h((0.13, -0.02, 0.12), (0.08, -0.3, 0), C1), HOLD_S),
        (0.60, h((0.15, -0.02, 0.14), (-0.08, -0.3, 0), C1), HOLD_S),
        (0.70, h((0.15, -0.02, 0.14), (0, -0.3, 0), 0.1), HOLD_S),
        (0.85, h((0.06, -0.02, 0.08), Z3, REST))],
        "reversible", [("Insert the {obj} into the socket held in the other hand.",
                        "Pull the {obj} out of the socket held in the other hand."),
                       ("Plug the {obj} in.", "Unplug the {obj}.")],
        ["cable", "key", "peg", "charger"], ["insert", "remove"]),
    _skill("press_trigger", 3.0, ("trigger", "pinch"), (PALM_IN, NEUTRAL), [
        (0.18, h(AIM, Z3, READY)), (0.32, h(AIM, (0.06, 0, 0), C1)), (0.46, h(AIM, Z3, READY)),
        (0.60, h(AIM, (0.06, 0, 0), C1)), (0.74, h(AIM, Z3, READY)),
        (0.88, h((0.01, 0.0, 0.06), Z3, REST))],
        "reset", [("Squeeze the trigger of the {obj} twice.", ""),
                  ("Spray with the {obj} by pressing its trigger.", ""),
                  ("Pull the trigger on the {obj} a couple of times.", "")],
        ["spray bottle", "glue gun", "water pistol", "drill"], ["press", "squeeze"]),
    _skill("hold_and_twist", 4.0, ("power", "power"), (PALM_DOWN, PALM_IN), [
        (0.14, h(LID, Z3, 0.2), HOLD_S), (0.21, h(LID, Z3, C1), HOLD_S),
        (0.38, h(LID, UNSCREW, C1), HOLD_S), (0.44, h(LID, UNSCREW, 0.2), HOLD_S),
        (0.56, h(LID, Z3, 0.2), HOLD_S), (0.62, h(LID, Z3, C1), HOLD_S),
        (0.79, h(LID, UNSCREW, C1), HOLD_S), (0.86, h((0.12, 0.11, 0.04), UNSCREW, 0.2), HOLD_S)],
        "reversible", [("Hold the {obj} with one hand and unscrew its lid with the other.",
                        "Hold the {obj} with one hand and screw its lid on with the other."),
                       ("Open the {obj} by twisting the cap off.",
                        "Close the {obj} by twisting the cap on.")],
        ["jar", "bottle", "thermos", "container"], ["unscrew", "screw"]),
    _skill("open_lid", 3.5, ("key", "flat"), (NEUTRAL, PALM_DOWN), [
        (0.20, h(EDGE, TILT, 0.2), BOX_S), (0.30, h(EDGE, TILT, C1), BOX_S),
        (0.55, h((0.06, 0.08, 0.10), (-1.1, 0, 0), C1), BOX_S),
        (0.70, h((0.06, 0.08, 0.10), (-1.1, 0, 0), 0.2), BOX_S),
        (0.85, h((0.03, 0.0, 0.06), Z3, REST))],
        "reversible", [("Open the lid of the {obj} while holding it steady.",
                        "Close the lid of the {obj} while holding it steady."),
                       ("Flip open the {obj} on the {surface}.",
                        "Flip the {obj} shut on the {surface}.")],
        ["box", "laptop", "cooler", "music box"], ["open", "close"]),
    _skill("push", 3.0, ("flat", "pinch"), (PALM_FORWARD, NEUTRAL), [
        (0.20, h((0.02, 0.05, 0.05), Z3, 0.9)), (0.55, h((0.02, 0.05, 0.25), (0.15, 0, 0), 0.9)),
        (0.65, h((0.02, 0.05, 0.25), (0.15, 0, 0), 0.9)), (0.85, h((0.02, 0.02, 0.08), Z3, REST))],
        "reset", [("Push the {obj} away from you across the {surface}.", ""),
                  ("Slide the {obj} forward with an open palm.", ""),
                  ("Shove the {obj} to the far side of the {surface}.", "")],
        ["box", "book", "tray", "door"], ["push"]),
    _skill("handover", 4.0, ("power", "power"), (PALM_IN, PALM_IN), [
        (0.20, h((0.0, -0.05, 0.12), Z3, C1)),
        (0.45, h(MEET, Z3, C1), h(MEET_S, Z3, 0.0)), (0.55, h(MEET, Z3, C1), h(MEET_S, Z3, C1)),
        (0.62, h(MEET, Z3, 0.0), h(MEET_S, Z3, C1)),
        (0.76, h((0.02, 0.0, 0.05), Z3, REST), h((0.02, -0.08, 0.12), Z3, C1)),
        (0.84, h(), h((0.02, -0.08, 0.12), Z3, 0.0))],
        "reset", [("Pass the {obj} from one hand to the other and set it down.", ""),
                  ("Hand the {obj} over to your other hand.", ""),
                  ("Transfer the {obj} between your hands.", "")],
        ["ball", "cup", "phone", "remote"], ["pass", "transfer"]),
    _skill("bimanual_lift", 3.5, ("power", "power"), (PALM_IN, PALM_IN), [
        (0.20, h(SIDES2, Z3, 0.2), h(SIDES2, Z3, 0.2)),
        (0.30, h(SIDES2, Z3, C1), h(SIDES2, Z3, C1)),
        (0.55, h(UP2, Z3, C1), h(UP2, Z3, C1)), (0.75, h(SIDES2, Z3, C1), h(SIDES2, Z3, C1)),
        (0.85, h(SIDES2, Z3, 0.2), h(SIDES2, Z3, 0.2))],
        "reset", [("Lift the {obj} with both hands and put it back down.", ""),
                  ("Use both hands to raise the {obj} off the {surface}.", ""),
                  ("Pick up the {obj} with two hands.", "")],
        ["box", "basket", "tray", "pot"], ["lift"]),
]}
"""The skill library, by name (14 skills)."""

CONFUSERS: dict[str, Skill] = {s.name: s for s in [
    # press_trigger's grip, place and orientation, one long squeeze instead of two presses
    _skill("squeeze_hold", 3.0, ("trigger", "pinch"), (PALM_IN, NEUTRAL), [
        (0.20, h(AIM, Z3, READY)), (0.36, h(AIM, (0.06, 0, 0), C1)),
        (0.70, h(AIM, (0.06, 0, 0), C1)), (0.88, h((0.01, 0.0, 0.06), Z3, REST))],
        "reset", [("Squeeze the trigger of the {obj} and hold it down.", ""),
                  ("Press the {obj}'s trigger once and keep it pressed.", ""),
                  ("Hold the trigger on the {obj} squeezed for a moment.", "")],
        ["spray bottle", "glue gun", "water pistol", "drill"], ["squeeze", "hold"]),
    # flick's grip and place, the index pressed down and lifted slowly: no snap
    _skill("tap", 1.8, ("flick", "pinch"), (NEUTRAL, NEUTRAL), [
        (0.25, h(FLICK, (0.2, 0, 0), C1)), (0.50, h(FLICK, (0.25, 0, 0), (1, 0.6, 1, 1, 1))),
        (0.62, h(FLICK, (0.2, 0, 0), C1)),
        (0.80, h((0.0, -0.04, 0.09), (0.2, 0, 0), (0.6, 0.6, 0.6, 0.6, 0.6)))],
        "reset", [("Tap the {obj} on the {surface} with your index finger.", ""),
                  ("Press the {obj} gently with the index finger.", ""),
                  ("Give the {obj} a light tap.", "")],
        ["paper ball", "bottle cap", "coin", "marble"], ["tap"]),
    # pick_and_place's grip and pick, set back down where it was picked: no transport
    _skill("pick_and_return", 4.0, ("tripod", "pinch"), (NEUTRAL, NEUTRAL), [
        (0.20, h(PICK, TILT, 0.0)), (0.30, h(PICK, TILT, C1)),
        (0.45, h((-0.05, 0.0, 0.15), Z3, C1)), (0.65, h(PICK, TILT, C1)),
        (0.75, h(PICK, TILT, 0.0)), (0.88, h((0.10, -0.02, 0.08), Z3, REST))],
        "reset", [("Pick up the {obj}, look at it and put it back where it was.", ""),
                  ("Lift the {obj} off the {surface} and set it back down in place.", ""),
                  ("Grab the {obj} and return it to the same spot.", "")],
        ["block", "apple", "stapler", "toy car"], ["pick", "return"]),
]}
"""Near-confusers of the co-training benchmark's target skills (press_trigger, flick,
pick_and_place): each shares its target's grip, place and orientation and differs in the
motion. Not in :data:`SKILLS` (so the default pools keep their 14 skills); a
:class:`simdex.synth.SynthConfig` names them in ``skills``."""
CONFUSER_OF = {"squeeze_hold": "press_trigger", "tap": "flick",
               "pick_and_return": "pick_and_place"}
LIBRARY: dict[str, Skill] = SKILLS | CONFUSERS
"""Every skill the generator can make."""
