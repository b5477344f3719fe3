"""Head-camera videos of retargeted robot episodes, so Stage III has a robot clip to compare.

A robot demonstration recorded on a real rig has a head camera; a retargeted one has none, so
this module draws one. The hand is drawn as its kinematic skeleton, the way
:func:`simdex.synth.egodex.render_video` draws a human's: per finger the chain of MuJoCo body
origins from the wrist site to the fingertip site, fingertips as white dots, the left hand green
and the right one red, over a 10 cm grid on a table plane 4 cm below the lowest wrist, with the
EgoDex intrinsics scaled to the frame size. The camera is either

- ``"head"`` (default): a head that follows the hands the way the synthetic human operator's
  does (:func:`simdex.synth.motion.camera`: eyes of a seated person, turned part of the way
  toward the hands, small seeded jitter), as on a teleoperation rig whose robot head tracks the
  operator's; the robot clip then moves like the human clips it is compared with; or
- ``"fixed"``: at the same eye position (:data:`HEAD`), looking at the episode's mean wrist.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from simdex.errors import SimdexError
from simdex.layout import FINGERS, HANDS

HEAD = np.array([0.02, 0.70, 0.18])
"""Eye position in the EgoDex body frame (x left, y up, z forward; m), as the synthetic
generator's seated operator (:func:`simdex.synth.motion.camera`)."""
COLORS = {"left": (80, 200, 80), "right": (80, 80, 220)}  # BGR, as the human renderer


class RobotSkeleton:
    """The drawable points of an embodiment's hands and the segments between them.

    Parameters
    ----------
    emb : Embodiment with ``kinematics = "mujoco"``, wrists and tips given as sites
    """

    def __init__(self, emb):
        import mujoco

        from simdex.robot.kinematics import ForwardKinematics

        self.fk = ForwardKinematics(emb)
        m = self.fk.model
        self.points: list[tuple[str, int]] = []     # ("site" | "body", id)
        self.segments: list[tuple[int, int, str]] = []  # (point, point, hand side)
        self.tips: list[int] = []
        self.wrists: list[int] = []  # per hand (left, right) the wrist site's point
        for side in HANDS:
            hand = emb.hands.get(side)
            if hand is None:
                continue
            wsite = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, hand.wrist.name)
            wbody = int(m.site_bodyid[wsite])
            ids = {("site", wsite): self._add("site", wsite)}
            self.wrists.append(ids[("site", wsite)])
            for f in FINGERS:
                if f not in hand.tips:
                    continue
                tsite = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, hand.tips[f].name)
                chain, b = [], int(m.site_bodyid[tsite])
                while b > 0 and b != wbody:  # bodies from the tip up to the wrist's
                    chain.append(("body", b))
                    b = int(m.body_parentid[b])
                chain = [("site", wsite)] + chain[::-1] + [("site", tsite)]
                for key in chain:
                    if key not in ids:
                        ids[key] = self._add(*key)
                for a, c in zip(chain[:-1], chain[1:], strict=True):
                    self.segments.append((ids[a], ids[c], side))
                self.tips.append(ids[("site", tsite)])

    def _add(self, kind: str, i: int) -> int:
        self.points.append((kind, i))
        return len(self.points) - 1

    def positions(self, columns: dict[str, np.ndarray]) -> np.ndarray:
        """Base-frame positions of every point per frame.

        Parameters
        ----------
        columns : feature name -> float array (n, dim), the dataset's state columns

        Returns
        -------
        float64 array of shape (n, n_points, 3)
        """
        import mujoco

        fk = self.fk
        m, d = fk.model, fk.data
        adr, q = fk.joint_values({k: np.asarray(v, np.float64) for k, v in columns.items()})
        site = np.array([k == "site" for k, _ in self.points])
        idx = np.array([i for _, i in self.points])
        out = np.empty((len(q), len(self.points), 3))
        for t in range(len(q)):
            d.qpos[:] = m.qpos0
            d.qpos[adr] = q[t]
            for dst, src, mul, off in fk.couple:
                d.qpos[dst] = d.qpos[src] * mul + off
            mujoco.mj_kinematics(m, d)
            out[t, site] = d.site_xpos[idx[site]]
            out[t, ~site] = d.xpos[idx[~site]]
            base_R, base_o = d.xmat[fk.base_id].reshape(3, 3), d.xpos[fk.base_id]
            out[t] = (out[t] - base_o) @ base_R
        return out


def fixed_camera(points: np.ndarray, body_to_base: np.ndarray, offset: np.ndarray
                 ) -> np.ndarray:
    """Base-to-camera poses (n, 4, 4), OpenCV axes, all looking at the mean of ``points``.

    ``points`` (n, k, 3) base frame; ``body_to_base`` (3, 3) and ``offset`` (3,) place the body
    frame in the base frame, as the retargeter does.
    """
    eye = body_to_base @ HEAD + offset
    up = body_to_base @ np.array([0.0, 1.0, 0.0])
    z = points.reshape(-1, 3).mean(axis=0) - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    R = np.stack([x, np.cross(z, x), z])  # rows: camera axes in the base frame
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, -R @ eye
    return np.repeat(T[None], len(points), axis=0)


def following_camera(wrists: np.ndarray, body_to_base: np.ndarray, offset: np.ndarray,
                     seed: int) -> np.ndarray:
    """Base-to-camera poses (n, 4, 4) of a head following the wrists ``(n, 2, 3)`` (base frame)
    like the synthetic operator's (:func:`simdex.synth.motion.camera`), jitter seeded."""
    from simdex.synth.motion import EpisodeParams, camera

    n = len(wrists)
    body = (wrists - offset) @ body_to_base  # base -> body frame
    p = EpisodeParams(n=n, speed=1.0, amp=1.0, scale=1.0, left_handed=False, reverse=False,
                      place=np.zeros(3), spread=0.0, phase0=0.0, sitting=True)
    C = camera(np.random.default_rng(seed), p, body)        # camera-to-body (n, 4, 4)
    base_of_body = np.eye(4)
    base_of_body[:3, :3], base_of_body[:3, 3] = body_to_base, offset
    return np.linalg.inv(base_of_body[None] @ C)


def _grid(eye: np.ndarray, height: float, fwd: np.ndarray, left: np.ndarray) -> np.ndarray:
    a, b = np.arange(-0.6, 0.61, 0.1), np.arange(0.1, 1.01, 0.1)
    o = np.array([eye[0], eye[1], height])
    segs = [(o + x * left + b[0] * fwd, o + x * left + b[-1] * fwd) for x in a]
    segs += [(o + a[0] * left + z * fwd, o + a[-1] * left + z * fwd) for z in b]
    return np.array(segs).reshape(-1, 3)


def render_robot_video(skel: RobotSkeleton, columns: dict[str, np.ndarray], path: str | Path,
                       body_to_base: np.ndarray, offset: np.ndarray,
                       size: tuple[int, int] = (320, 180), camera: str = "head",
                       seed: int = 0, track: list | None = None) -> int:
    """Draw one episode into an mp4 (30 fps, mp4v) with exactly one frame per state row.

    Parameters
    ----------
    skel : the embodiment's :class:`RobotSkeleton`
    columns : feature name -> float array (n, dim) of the episode
    path : the mp4 to write (through a temporary name)
    body_to_base, offset : the retargeter's body-to-base rotation (3, 3) and origin (3,)
    size : (width, height) in pixels
    camera : ``"head"`` (follows the hands) or ``"fixed"``, see the module docstring
    seed : the head's jitter
    track : when a list, the hands' projection is appended to it: float32 ``(n, k, 2)``, the
        wrist and fingertip sites in image coordinates over the frame size, NaN behind the
        camera (what :func:`simdex.cascade.flow.hand_track` reads from ``<video>.hands.npy``)

    Returns
    -------
    int : frames written
    """
    import cv2

    from simdex.sources.egodex import DEFAULT_INTRINSIC

    w, h = size
    K = np.diag([w / 1920, h / 1080, 1.0]) @ DEFAULT_INTRINSIC.astype(np.float64)
    pts = skel.positions(columns)                                   # (n, k, 3)
    if camera == "fixed":
        T = fixed_camera(pts, body_to_base, offset)
    elif camera == "head":
        T = following_camera(pts[:, skel.wrists], body_to_base, offset, seed)
    else:
        raise SimdexError(f"camera {camera!r}: expected 'head' or 'fixed'")
    eye = body_to_base @ HEAD + offset
    grid = _grid(eye, pts[:, skel.wrists, 2].min() - 0.04, body_to_base[:, 2], body_to_base[:, 0])
    cam = np.concatenate([pts, np.broadcast_to(grid, (len(pts),) + grid.shape)], axis=1)
    c = np.einsum("nij,nkj->nki", T[:, :3, :3], cam) + T[:, None, :3, 3]
    uv = np.clip((c @ K.T)[..., :2] / np.maximum(c[..., 2:3], 1e-6), -1e4, 1e4).astype(np.int32)
    ok = c[..., 2] > 0.05
    k = pts.shape[1]
    if track is not None:
        hand = skel.wrists + skel.tips
        xy = (c[:, hand] @ K.T)[..., :2] / np.maximum(c[:, hand, 2:3], 1e-6) / np.array([w, h])
        xy[~ok[:, hand]] = np.nan
        track.append(xy.astype(np.float32))
    path = Path(path)
    tmp = path.with_name(f".{path.stem}.tmp-{os.getpid()}.mp4")
    writer = cv2.VideoWriter(str(tmp), cv2.VideoWriter_fourcc(*"mp4v"), 30.0, (w, h))
    try:
        for t in range(len(pts)):
            img = np.full((h, w, 3), 40, np.uint8)
            for i in range(k, c.shape[1], 2):
                if ok[t, i] and ok[t, i + 1]:
                    cv2.line(img, tuple(uv[t, i]), tuple(uv[t, i + 1]), (90, 90, 90), 1)
            for a, b, side in skel.segments:
                if ok[t, a] and ok[t, b]:
                    cv2.line(img, tuple(uv[t, a]), tuple(uv[t, b]), COLORS[side], 2)
            for i in skel.tips:
                if ok[t, i]:
                    cv2.circle(img, tuple(uv[t, i]), 2, (255, 255, 255), -1)
            writer.write(img)
    finally:
        writer.release()
    os.replace(tmp, path)
    return len(pts)


class ClipWriter:
    """Clips of a dataset's episodes, one mp4 each in a scratch folder beside ``out``.

    ``add(state)`` renders the next episode; ``paths`` go to
    :func:`simdex.sources.lerobot_write.write_lerobot_v30` as the video feature :attr:`KEY`;
    :meth:`hands_file` is the hands' projection of the concatenated video (the rendering camera
    is known, so Stage III can weight flow around the hands); ``close()`` removes the scratch
    folder.
    """

    KEY = "observation.images.head"

    def __init__(self, emb, feature: str, body_to_base: np.ndarray, offset: np.ndarray,
                 out: str | Path, size: tuple[int, int] = (320, 180), camera: str = "head"):
        import tempfile

        out = Path(out)
        self.feature, self.size, self.camera = feature, size, camera
        self.body_to_base, self.offset = body_to_base, offset
        self.skel = RobotSkeleton(emb)
        out.parent.mkdir(parents=True, exist_ok=True)
        self.dir = Path(tempfile.mkdtemp(prefix=f".{out.name}.clips-", dir=out.parent))
        self.paths: list[Path] = []
        self.tracks: list[np.ndarray] = []

    def add(self, state: np.ndarray) -> None:
        """Render one episode's states ``(n, D)``."""
        path = self.dir / f"{len(self.paths):06d}.mp4"
        render_robot_video(self.skel, {self.feature: state}, path, self.body_to_base,
                           self.offset, self.size, self.camera, seed=len(self.paths),
                           track=self.tracks)
        self.paths.append(path)

    def hands_file(self) -> tuple[str, bytes]:
        """(path inside the dataset, ``.npy`` bytes) of the hands' projection, float32
        ``(frames, k, 2)``, beside the one video file the episodes are written to."""
        import io

        from simdex.sources.lerobot_write import VIDEO_PATH

        buf = io.BytesIO()
        np.save(buf, np.concatenate(self.tracks), allow_pickle=False)
        rel = VIDEO_PATH.format(video_key=self.KEY, chunk_index=0, file_index=0)
        return rel[:-len(".mp4")] + ".hands.npy", buf.getvalue()

    def feature_info(self) -> dict:
        """The LeRobot feature entry of the clips."""
        return {"dtype": "video", "shape": [self.size[1], self.size[0], 3],
                "names": ["height", "width", "channels"]}

    def close(self) -> None:
        import shutil

        shutil.rmtree(self.dir, ignore_errors=True)
