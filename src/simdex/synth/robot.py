"""Teleoperation-like robot demonstrations, made by retargeting human hand motion onto a robot.

This is what a teleoperation rig does with a tracked operator, done offline on EgoDex episodes
(real ones, or the synthetic skill episodes of :mod:`simdex.synth.egodex`):

1. the human episode goes through :mod:`simdex.sources.egodex` to an
   :class:`~simdex.store.EpisodeRecord`: canonical wrist poses in the body frame and wrist-local
   fingertips in the canonical wrist frame;
2. **wrist pose copied**: the canonical wrist frame is mapped back to the robot's native wrist
   frame with the robot's fixed canonical axes (``R_native = C Mᵀ``, ``M`` from the robot
   model's knuckles, :class:`simdex.robot.kinematics.ForwardKinematics`), placed in the robot's
   base frame (:data:`BODY_TO_BASE`, lifted by ``base_offset``) and written as the hand's
   floating mount joints (3 slides, 3 intrinsic hinges, angles unwrapped over time);
3. **fingers by IK**: the human fingertips, moved to the native wrist frame (``M p``) and scaled
   by ``robot hand length / human hand length``, are the targets of damped least squares IK
   (:class:`simdex.robot.ik.FingertipIK`) over the hand joints, warm-started frame to frame;
   the wrist joints (WRJ1, WRJ0) stay at zero since the wrist pose is copied whole;
4. frames where the human hand is not valid are bridged: wrist positions and fingertip targets
   interpolated, rotations slerped, ends held; a hand never valid rests at a fixed pose;
5. the joint states are ``observation.state``, the next frame's state is ``action`` (the last
   frame repeats its own), the episode's instruction is its LeRobot task, and everything is
   written as a LeRobot v3.0 dataset with the embodiment files inside it (``embodiment/``).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from simdex.errors import SimdexError
from simdex.layout import FINGERS, FPS, HANDS, WINDOW, tips_slice
from simdex.robot.ik import FingertipIK, HandChain, IKConfig
from simdex.store import LEFT, RIGHT, EpisodeRecord

log = logging.getLogger(__name__)

HUMAN_HAND_LENGTH = 0.184
"""m: wrist to middle knuckle plus the middle finger's three bones, the median over the real
EgoDex sample episodes (8.7 cm + 9.7 cm)."""
BODY_TO_BASE = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
"""Rotation from the EgoDex body frame (x left, y up, z forward) to a robot base frame
(x forward, y left, z up)."""
MOUNT = ("mount_x", "mount_y", "mount_z", "mount_yaw", "mount_pitch", "mount_roll")
REST_WRIST = {"left": (0.35, 0.2, -0.25), "right": (0.35, -0.2, -0.25)}
"""Wrist position (m, base frame, before ``base_offset``) of a hand never seen in an episode."""


@dataclass(frozen=True)
class RetargetConfig:
    """Retargeting settings.

    Attributes
    ----------
    human_hand_length : float   m, see :data:`HUMAN_HAND_LENGTH`
    base_offset : (3,) floats   where the body frame's origin (the hip) lands in the base frame
    ik : IKConfig
    """

    human_hand_length: float = HUMAN_HAND_LENGTH
    base_offset: tuple[float, float, float] = (0.0, 0.0, 1.0)
    ik: IKConfig = field(default_factory=IKConfig)


@dataclass(frozen=True)
class RobotEpisode:
    """One retargeted episode.

    Attributes
    ----------
    state : float32 array of shape (n, D)    joint states, the embodiment's state columns
    action : float32 array of shape (n, D)   next-frame state
    residual : float64 array of shape (n, 2, 5)
        Fingertip IK residual in metres at *human* scale (robot residual / scale); NaN where
        the human hand was not valid.
    human_valid : uint8 array of shape (n,)  the human validity bits
    """

    state: np.ndarray
    action: np.ndarray
    residual: np.ndarray
    human_valid: np.ndarray


def _bridge(x: np.ndarray, ok: np.ndarray) -> np.ndarray:
    """Values (n, ...) with the rows where ``ok`` is False interpolated from the valid ones."""
    idx = np.flatnonzero(ok)
    t = np.arange(len(x))
    flat = x.reshape(len(x), -1)
    out = np.stack([np.interp(t, idx, flat[idx, c]) for c in range(flat.shape[1])], axis=1)
    return out.reshape(x.shape)


def _bridge_rot(R: np.ndarray, ok: np.ndarray) -> np.ndarray:
    idx = np.flatnonzero(ok)
    if len(idx) == 1:
        return np.repeat(R[idx], len(R), axis=0)
    t = np.clip(np.arange(len(R)), idx[0], idx[-1])
    return Slerp(idx.astype(np.float64), Rotation.from_matrix(R[idx]))(t).as_matrix()


class RobotRetargeter:
    """Human :class:`EpisodeRecord` → joint states of a floating-mount hand embodiment.

    The embodiment's hands must be mounted like ``shadow_bimanual``'s: per hand six mapped
    joints named ``<prefix>mount_{x,y,z,yaw,pitch,roll}`` (world slides, then three hinges
    about coordinate axes), the wrist given as a site, the fingertips as sites.

    Parameters
    ----------
    embodiment : built-in name or TOML path
    config : RetargetConfig, optional
    """

    def __init__(self, embodiment: str = "shadow_bimanual", config: RetargetConfig | None = None):
        from simdex.robot.embodiment import Embodiment
        from simdex.robot.kinematics import ForwardKinematics

        self.config = config or RetargetConfig()
        self.emb = Embodiment.load(embodiment)
        fk = ForwardKinematics(self.emb)
        self.model, self.axes = fk.model, fk.axes  # axes (2, 3, 3): native -> canonical
        feats = {j.feature for h in self.emb.hands.values() for j in h.joints}
        if len(feats) != 1:
            raise SimdexError(f"{self.emb.path}: retargeting writes one state feature; the "
                              f"joints map to {sorted(feats)}")
        self.state_feature = feats.pop()
        self.state_names: list[str] = [""] * (1 + max(j.index for h in self.emb.hands.values()
                                                      for j in h.joints))
        for hand in self.emb.hands.values():
            for j in hand.joints:
                self.state_names[j.index] = j.joint
        self.hands = [self._hand(s) for s in HANDS]
        self.ik = FingertipIK(self.model, [h["chain"] for h in self.hands], self.config.ik)
        self.rest_q = self.ik.rest()
        self.rest_tips = self.ik.local_tips(self.rest_q)  # (2, 5, 3)
        self.scale = self._hand_length() / self.config.human_hand_length
        self.mounts = self._mount_frames()

    def _hand(self, side: str) -> dict:
        import mujoco

        hand = self.emb.hands.get(side)
        if hand is None or hand.wrist.kind != "site":
            raise SimdexError(f"{self.emb.path}: hands.{side} needs a wrist site for retargeting")
        m = self.model
        names = {j.joint: j for j in hand.joints}
        mount = [n for n in names if any(n.endswith(s) for s in MOUNT)]
        if len(mount) != 6:
            raise SimdexError(f"{self.emb.path}: hands.{side} needs the six mount joints {MOUNT}")
        mount.sort(key=lambda n: MOUNT.index(n[n.index("mount_"):]))
        jid = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n) for n in mount]
        seq = "".join("XYZ"[int(np.argmax(np.abs(m.jnt_axis[j])))] for j in jid[3:])
        hinge_body = int(m.jnt_bodyid[jid[3]])
        wrist_body = int(m.site_bodyid[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE,
                                                          hand.wrist.name)])
        ancestors, b = set(), wrist_body
        while b > 0:
            ancestors.add(b)
            b = int(m.body_parentid[b])
        driven = {int(m.eq_obj1id[e]) for e in range(m.neq)
                  if m.eq_type[e] == mujoco.mjtEq.mjEQ_JOINT}
        # solved: the hand's joints below the wrist and not driven by a coupling; joints
        # between the mount and the wrist (WRJ1, WRJ0) stay at qpos0
        ids = {n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n) for n in names}
        solved = tuple(n for n, i in ids.items() if n not in mount and i not in driven
                       and int(m.jnt_bodyid[i]) not in ancestors)
        tips = tuple(hand.tips[f].name if f in hand.tips else "" for f in FINGERS)
        return dict(side=side, map=names, mount=mount, seq=seq, hinge_body=hinge_body,
                    chain=HandChain(hand.wrist.name, tips, solved))

    def _mount_frames(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """Per hand (R_hinge (3, 3), T_offset (4, 4)): the hinge body's fixed world rotation at
        zero and the wrist site's pose in the hinge body, both at qpos0."""
        import mujoco

        d = mujoco.MjData(self.model)
        d.qpos[:] = self.model.qpos0
        mujoco.mj_kinematics(self.model, d)
        out = []
        for h in self.hands:
            b = h["hinge_body"]
            s = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_SITE, h["chain"].wrist_site)
            Rb, ob = d.xmat[b].reshape(3, 3), d.xpos[b]
            Rs, os_ = d.site_xmat[s].reshape(3, 3), d.site_xpos[s]
            T = np.eye(4)
            T[:3, :3], T[:3, 3] = Rb.T @ Rs, Rb.T @ (os_ - ob)
            out.append((Rb.copy(), T))
        return out

    def _hand_length(self) -> float:
        """Wrist to middle knuckle plus middle knuckle to middle tip, at rest (m)."""
        import mujoco

        hand = self.emb.hands.get("right") or next(iter(self.emb.hands.values()))
        h = HANDS.index(hand.side)
        d = self.ik.data
        self.ik.local_tips(self.rest_q)
        kn = hand.knuckles.get("middle")
        if kn is None:  # a hand framed by a body's axes (a gripper): its reach is its farthest tip
            return float(np.nanmax(np.linalg.norm(self.rest_tips[h], axis=-1)))
        b = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, kn.name)
        w = self.ik.wrist_poses()[h]
        knuckle = w[:3, :3].T @ (d.xpos[b] - w[:3, 3])
        tip = self.rest_tips[h, FINGERS.index("middle")]
        return float(np.linalg.norm(knuckle) + np.linalg.norm(tip - knuckle))

    # -- one episode ----------------------------------------------------------------------
    def _wrist_targets(self, rec: EpisodeRecord, h: int, ok: np.ndarray
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Base-frame native wrist rotations (n, 3, 3), positions (n, 3) and native-frame
        scaled fingertip targets (n, 5, 3) of hand ``h``, bridged over invalid frames."""
        n = rec.n_frames
        off = np.asarray(self.config.base_offset, dtype=np.float64)
        if not ok.any():  # the rest pose: mount rotation at zero, fingers at rest
            Rb, T = self.mounts[h]
            R = np.repeat((Rb @ T[:3, :3])[None], n, axis=0)
            o = np.tile(np.asarray(REST_WRIST[HANDS[h]]) + off, (n, 1))
            return R, o, np.repeat(self.rest_tips[h][None], n, axis=0)
        C = rec.wrist[:, h, :, :3].astype(np.float64)
        o = rec.wrist[:, h, :, 3].astype(np.float64)
        M = self.axes[h]
        R_native = C @ M.T  # proper for both hands: C and M are both mirrored for the left
        p = rec.action[:, tips_slice(h)].astype(np.float64).reshape(n, 5, 3)
        tips = np.einsum("ij,nkj->nki", M, p) * self.scale
        R_native, o, tips = _bridge_rot(R_native, ok), _bridge(o, ok), _bridge(tips, ok)
        return BODY_TO_BASE @ R_native, o @ BODY_TO_BASE.T + off, tips

    def _mount_values(self, h: int, R: np.ndarray, o: np.ndarray) -> np.ndarray:
        """Mount joint values (n, 6) that put the wrist site at poses (R, o) in the base."""
        Rb, T = self.mounts[h]
        chain = np.einsum("ji,njk,lk->nil", Rb, R, T[:3, :3])  # Rbᵀ R T_Rᵀ
        angles = np.unwrap(Rotation.from_matrix(chain).as_euler(self.hands[h]["seq"]), axis=0)
        pos = o - np.einsum("nij,j->ni", R @ T[:3, :3].T, T[:3, 3])
        return np.concatenate([pos, angles], axis=1)

    def retarget(self, rec: EpisodeRecord) -> RobotEpisode:
        """Joint states and actions of one human episode.

        Parameters
        ----------
        rec : EpisodeRecord from :func:`simdex.sources.egodex.process_episode`

        Returns
        -------
        RobotEpisode
        """
        n = rec.n_frames
        if n < 1:
            raise SimdexError(f"{rec.path}: empty episode")
        targets = np.zeros((n, 2, 5, 3))
        mounts = []
        for h, bit in enumerate((LEFT, RIGHT)):
            ok = (rec.valid & bit) > 0
            R, o, targets[:, h] = self._wrist_targets(rec, h, ok)
            mounts.append(self._mount_values(h, R, o))
        for h in range(2):  # a hand without this finger: no target
            for k, s in enumerate(self.hands[h]["chain"].tip_sites):
                if not s:
                    targets[:, h, k] = np.nan
        res = self.ik.solve(targets, self.rest_q)
        state = np.zeros((n, len(self.state_names)))
        for h, hand in enumerate(self.hands):
            for name, jm in hand["map"].items():
                if name in hand["mount"]:
                    v = mounts[h][:, hand["mount"].index(name)]
                else:
                    adr = self.model.jnt_qposadr[self.model.joint(name).id]
                    v = res.qpos[:, adr]
                state[:, jm.index] = (v - jm.offset) / jm.scale
        action = np.concatenate([state[1:], state[-1:]], axis=0)
        residual = res.residual / self.scale
        for h, bit in enumerate((LEFT, RIGHT)):
            residual[(rec.valid & bit) == 0, h] = np.nan
        return RobotEpisode(state.astype(np.float32), action.astype(np.float32), residual,
                            rec.valid.astype(np.uint8))

    def features(self) -> dict[str, dict]:
        """LeRobot features of the retargeted episodes."""
        ft = {"dtype": "float32", "shape": [len(self.state_names)], "names": self.state_names}
        return {self.state_feature: dict(ft), "action": dict(ft)}


def floating_mounts(emb) -> bool:
    """Whether every hand is a floating hand as ``shadow_bimanual``'s: a wrist site and the six
    mapped joints ``<prefix>mount_{x,y,z,yaw,pitch,roll}`` (the wrist pose is then copied)."""
    return all(h.wrist.kind == "site"
               and sum(any(j.joint.endswith(m) for m in MOUNT) for j in h.joints) == 6
               for h in emb.hands.values())


def make_retargeter(embodiment, config: RetargetConfig | None = None):
    """The retargeter for an embodiment: :class:`RobotRetargeter` (wrist pose copied into the
    mount joints) for floating hands, else :class:`simdex.synth.robot_chain.ChainRetargeter`
    (whole-chain IK: arms, URDFs, bodies without sites)."""
    from simdex.robot.embodiment import Embodiment
    from simdex.synth.robot_chain import ChainRetargeter

    emb = embodiment if isinstance(embodiment, Embodiment) else Embodiment.load(embodiment)
    if emb.kinematics == "mujoco" and floating_mounts(emb):
        return RobotRetargeter(str(emb.path), config)
    return ChainRetargeter(emb, config)


# ---------------------------------------------------------------------------------------------
# Datasets.


@dataclass
class SynthRobotReport:
    """What :func:`synth_robot` wrote.

    Attributes
    ----------
    out : str                        the dataset folder
    n_episodes, n_frames : int
    errors : list of (source, reason) human inputs that were skipped
    residual_mm : dict               fingertip IK residual over valid human frames, human scale:
                                     median, p95, max (mm)
    ik_frames_per_s : float          IK speed over the whole job
    scale : float                    robot / human hand length
    """

    out: str
    n_episodes: int
    n_frames: int
    errors: list[tuple[str, str]]
    residual_mm: dict[str, float]
    ik_frames_per_s: float
    scale: float


def _human_sources(egodex: list, root, skills: list[str], episodes: int, seed: int):
    """Yield (source description, EpisodeRecord or the InputError that rejected it)."""
    import zlib

    from simdex.errors import InputError
    from simdex.sources.egodex import process_episode, read_raw

    for p in egodex:
        path = Path(p)
        try:
            yield str(path), process_episode(read_raw(path, Path(root) if root else path.parent))
        except InputError as e:
            yield str(path), e
    if skills:
        from simdex.synth.egodex import SynthConfig, generate_episode

        cfg = SynthConfig(seed=seed, skills=tuple(skills))
        cfg.skill_names()  # raises on an unknown skill before any work
        salt = zlib.crc32(b"robot")  # not the streams of write_egodex/synth_pool: no copies
        for skill in skills:
            for i in range(episodes):
                ss = np.random.SeedSequence([seed, salt, zlib.crc32(skill.encode()), i])
                raw = generate_episode(np.random.default_rng(ss), skill, cfg,
                                       path=f"synth/{skill}/{i}.hdf5")
                try:
                    yield f"skill:{skill}/{i}", process_episode(raw)
                except InputError as e:
                    yield f"skill:{skill}/{i}", e


def _embodiment_files(emb) -> dict[str, bytes]:
    """The embodiment's TOML, model and licence notes, for ``embodiment/`` in the dataset."""
    folder = emb.path.parent
    files = {f"embodiment/{p.relative_to(folder)}": p.read_bytes() for p in emb.files()}
    for extra in ("LICENSE", "LICENSE.md", "LICENSE.txt", "NOTICE.md", "README.md"):
        if (folder / extra).is_file():
            files[f"embodiment/{extra}"] = (folder / extra).read_bytes()
    return files


def synth_robot(out: str | Path, egodex: list | tuple = (), root: str | Path | None = None,
                skills: list | tuple = (), episodes: int = 0, seed: int = 0,
                embodiment: str = "shadow_bimanual", config: RetargetConfig | None = None,
                overwrite: bool = False, min_frames: int = WINDOW,
                progress=None, video: bool = False,
                video_size: tuple[int, int] = (320, 180)) -> SynthRobotReport:
    """Make a LeRobot v3.0 dataset of retargeted demonstrations.

    Parameters
    ----------
    out : the dataset folder
    egodex : EgoDex ``.hdf5`` files (real episodes)
    root : their source root (relative paths in provenance); default each file's folder
    skills : synthetic skills (:data:`simdex.synth.skills.SKILLS`), ``episodes`` of each
    episodes : synthetic episodes per skill
    seed : seed of the synthetic episodes
    embodiment : built-in name or TOML path: any "mujoco" embodiment (floating hands by wrist
        copy, arms by whole-chain IK: :func:`make_retargeter`)
    config : RetargetConfig
    overwrite : replace an existing dataset
    min_frames : human episodes shorter than this are skipped (default one 31-frame window,
        the shortest episode a robot store imports)
    progress : optional ``callable(done, total)``
    video : also draw each episode's head-camera clip (:mod:`simdex.synth.robot_video`) as the
        video feature ``observation.images.head``, for Stage III
    video_size : (width, height) of those clips

    Returns
    -------
    SynthRobotReport

    Raises
    ------
    SimdexError
        When no episode could be made, or ``out`` exists and ``overwrite`` is False.
    """
    import json

    from simdex.sources.lerobot_write import write_lerobot_v30

    out = Path(out)
    if out.exists() and not overwrite:
        raise SimdexError(f"{out}: already exists (use --overwrite to replace it)")
    rt = make_retargeter(embodiment, config)
    total = len(egodex) + len(skills) * episodes
    eps, tasks, meta, errors, residuals, ik_time = [], [], [], [], [], 0.0
    clips = _clips(rt, out, video_size) if video else None
    for done, (src, rec) in enumerate(_human_sources(list(egodex), root, list(skills),
                                                     episodes, seed), 1):
        if not isinstance(rec, Exception) and rec.n_frames < min_frames:
            rec = SimdexError(f"{src}: {rec.n_frames} frames, shorter than {min_frames}")
        if isinstance(rec, Exception):
            log.warning("skipped %s: %s", src, rec)
            errors.append((src, str(rec)))
        else:
            ep = rt.retarget(rec)
            ik_time += rec.n_frames / max(rt.ik.frames_per_s, 1e-9)
            eps.append({rt.state_feature: ep.state, "action": ep.action})
            if clips is not None:
                clips.add(ep.state)
            tasks.append(rec.instruction)
            residuals.append(ep.residual[np.isfinite(ep.residual)] * 1000)
            meta.append(_episode_meta(len(eps) - 1, src, rec, residuals[-1]))
        if progress:
            progress(done, total)
    if not eps:
        if clips is not None:
            clips.close()
        raise SimdexError(f"{out}: no episode could be made ({len(errors)} skipped inputs)")
    r = np.concatenate(residuals)
    stats = ({"median": float(np.median(r)), "p95": float(np.percentile(r, 95)),
              "max": float(r.max())} if len(r) else {})
    files = _embodiment_files(rt.emb)
    prov = _provenance(rt, seed, stats, meta, errors, egodex)
    files["simdex_synth.json"] = (json.dumps(prov, indent=2, sort_keys=True) + "\n").encode()
    features = rt.features()
    try:
        if clips is not None:
            features[clips.KEY] = clips.feature_info()
            rel, data = clips.hands_file()
            files[rel] = data
        write_lerobot_v30(out, eps, features, FPS, tasks, robot_type=rt.emb.name,
                          extra_files=files, overwrite=overwrite,
                          videos={clips.KEY: clips.paths} if clips is not None else None)
    finally:
        if clips is not None:
            clips.close()
    n_frames = sum(len(e["action"]) for e in eps)
    return SynthRobotReport(str(out), len(eps), n_frames, errors, stats,
                            n_frames / ik_time if ik_time > 0 else 0.0, rt.scale)


def _clips(rt: RobotRetargeter, out: Path, size: tuple[int, int]):
    from simdex.synth.robot_video import ClipWriter

    if not isinstance(rt, RobotRetargeter):  # an arm: the head where the mapping puts it
        R, off = rt.body_frame()
        return ClipWriter(rt.emb, rt.state_feature, R, off, out, size)
    return ClipWriter(rt.emb, rt.state_feature, BODY_TO_BASE,
                      np.asarray(rt.config.base_offset, np.float64), out, size)


def _episode_meta(index: int, src: str, rec: EpisodeRecord, res_mm: np.ndarray) -> dict:
    """One episode's provenance: where it came from and its true task."""
    return {"episode_index": index, "source": src, "path": rec.path, "task": rec.task,
            "instruction": rec.instruction, "n_frames": rec.n_frames,
            "human_valid_left": float(((rec.valid & LEFT) > 0).mean()),
            "human_valid_right": float(((rec.valid & RIGHT) > 0).mean()),
            "residual_mm_median": float(np.median(res_mm)) if len(res_mm) else None}


def _provenance(rt: RobotRetargeter, seed: int, stats: dict, meta: list, errors: list,
                egodex) -> dict:
    from simdex.io import sha256_file

    return {"generator": "simdex synth robot", "embodiment": rt.emb.name,
            "embodiment_sha256": rt.emb.checksum(), "scale": rt.scale, "seed": seed,
            "retarget": _retarget_settings(rt),
            "residual_mm": stats, "episodes": meta, "errors": [list(e) for e in errors],
            "inputs": {str(p): sha256_file(p) for p in egodex if Path(p).is_file()}}


def _retarget_settings(rt) -> dict:
    """The retargeting settings recorded in ``simdex_synth.json``."""
    from dataclasses import asdict

    if isinstance(rt, RobotRetargeter):
        return {"human_hand_length": rt.config.human_hand_length,
                "base_offset": list(rt.config.base_offset), "ik": vars(rt.config.ik)}
    return {"method": "chain", "human_hand_length": rt.config.human_hand_length,
            "arm": asdict(rt.arm), "arm_scale": rt.arm_scale.tolist(),
            "wrist_center": {HANDS[h]: c.tolist() for h, c in rt.centers.items()}}
