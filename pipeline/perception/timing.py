"""When a frame was exposed: commands interpolated at a frame's exposure time, and the camera's latency.

A camera driver usually stamps a frame when it arrives, 20-100 ms after its exposure. Where a robot
streams its commands (ros2_control at 100-1000 Hz) a frame is paired with the command interpolated at
``stamp - latency``; where it holds each command until the next step (a stop-and-go log) the
latest command before the frame is the one it shows, and the latency is 0 (the extraction also
takes a log with about one command per frame for one that holds them, however short its steps).

The latency is estimated as the offset that best explains the observed poses by the commands. The
pose of a part relative to its neighbour across one joint is, exactly, affine in that joint's cos
and sin (a revolute joint) or value (a prismatic one), whatever the rest of the arm does; over a
whole log the arm passes the same joint angle many times, at different speeds and in both
directions, and only the right offset makes every pass agree. The pairs of parts one joint explains
are found in the data (no structure is known yet); the offset is searched coarse to fine over
[0, `max_latency_s`].
"""
from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from pipeline.transforms import invert, matrix_from_pose

#: commands closer together than this stream (a controller's rate); farther apart, each is held
STREAM_MAX_GAP_NS = 100_000_000
#: the default search range of the latency, s
MAX_LATENCY_S = 0.25
#: pairs of parts seen together in fewer frames are not used
MIN_PAIR_FRAMES = 30
#: a joint whose commands span less than this (rad or m) over a pair's frames does not explain it
MIN_JOINT_RANGE = 0.2
#: the fraction of a pair's relative-pose variance one joint must explain to be used
MIN_EXPLAINED = 0.97
#: m per unit of a rotation matrix entry in the relative-pose features (a 0.1 m lever arm)
ROTATION_SCALE_M = 0.1
#: a joint moving slower than this (rad/s or m/s) is not moving
MOVING_SPEED = 0.05
#: the latency is estimated only when the arm moves at this fraction of the frames at least
MIN_MOVING_FRACTION = 0.3


@dataclass(frozen=True)
class CommandTrack:
    """Commands as sent: ``t_ns`` ``(n,)`` increasing, ``values`` ``(n, n_joints)``."""

    t_ns: np.ndarray
    values: np.ndarray

    @property
    def streams(self) -> bool:
        """Whether the commands stream (their median spacing is at most `STREAM_MAX_GAP_NS`)."""
        return len(self.t_ns) >= 3 and float(np.median(np.diff(self.t_ns))) <= STREAM_MAX_GAP_NS

    def at(self, t_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The commanded values ``(m, n_joints)`` at times ``(m,)`` and whether there was a command by
        then ``(m,)``: interpolated between commands at most `STREAM_MAX_GAP_NS` apart, else the latest
        held."""
        t = np.asarray(t_ns, dtype=np.float64)
        ct = self.t_ns.astype(np.float64)
        i = np.searchsorted(ct, t, side="right") - 1
        valid = i >= 0
        i = np.clip(i, 0, len(ct) - 1)
        j = np.minimum(i + 1, len(ct) - 1)
        gap = ct[j] - ct[i]
        w = np.where((j > i) & (gap <= STREAM_MAX_GAP_NS) & (gap > 0), (t - ct[i]) / np.where(gap > 0, gap, 1.0), 0.0)
        w = np.clip(w, 0.0, 1.0)[:, None]
        return (1 - w) * self.values[i] + w * self.values[j], valid


@dataclass(frozen=True)
class LatencyEstimate:
    """The camera's latency (s) and how it was found: ``estimated``, ``given``, or ``none`` (commands
    held, or too little motion: `note` says why; the latency is then 0)."""

    latency_s: float
    method: str
    note: str = ""
    #: residual RMS (m) of the positions at the estimate and at 0 (estimated only)
    residual_m: float | None = None
    residual_at_zero_m: float | None = None


def moving_fraction(track: CommandTrack, frame_t_ns: np.ndarray) -> float:
    """The fraction of the frames at which some commanded joint moves faster than `MOVING_SPEED`."""
    h = 10_000_000
    a, _ = track.at(frame_t_ns - h)
    b, _ = track.at(frame_t_ns + h)
    speed = np.abs(b - a).max(axis=1) / (2 * h * 1e-9)
    return float(np.mean(speed > MOVING_SPEED)) if len(speed) else 0.0


def _relative_features(a_t: np.ndarray, a_q: np.ndarray, b_t: np.ndarray, b_q: np.ndarray) -> np.ndarray:
    """``(k, 12)`` features of ``a_from_b`` (translation m, rotation entries scaled by `ROTATION_SCALE_M`)."""
    a_from_b = invert(matrix_from_pose(a_t, a_q)) @ matrix_from_pose(b_t, b_q)
    return np.hstack([a_from_b[:, :3, 3], ROTATION_SCALE_M * a_from_b[:, :3, :3].reshape(-1, 9)])


def _basis(q: np.ndarray) -> np.ndarray:
    """``(k, 4)``: what a revolute (cos, sin) or prismatic (q) joint makes the entries of a transform across
    it affine in."""
    return np.stack([np.ones_like(q), np.cos(q), np.sin(q), q], axis=1)


def _sse(q: np.ndarray, y: np.ndarray) -> float:
    a = _basis(q)
    coef, *_ = np.linalg.lstsq(a, y, rcond=1e-10)
    r = y - a @ coef
    return float(np.sum(r * r))


def estimate_latency(track: CommandTrack, frame_t_ns: np.ndarray,
                     poses: Mapping[str, tuple[np.ndarray, np.ndarray, np.ndarray]], *,
                     max_latency_s: float = MAX_LATENCY_S) -> LatencyEstimate:
    """The camera latency that best explains the observed poses by the commands.

    `frame_t_ns` ``(m,)``: the frames' stamps; `poses`: part -> (frame indices ``(k,)``, camera-frame
    translations ``(k, 3)`` m, quaternions ``(k, 4)`` xyzw). Every pair of parts seen together whose
    relative pose one commanded joint explains (the transform across one joint is affine in its cos,
    sin (revolute) or value (prismatic), exactly) scores an offset by how well that joint's commands at
    ``stamp - offset`` explain it; coarse (10 ms) then fine (1 ms) search over [0, `max_latency_s`],
    the minimum refined by a parabola. Commands that are held, an arm that hardly moves, or no pair
    that one joint explains give 0 and say so."""
    frame_t_ns = np.asarray(frame_t_ns, dtype=np.int64)
    if not track.streams:
        return LatencyEstimate(0.0, "none", "the commands are held from one step to the next (no latency to "
                                            "estimate; frames are paired with the latest command)")
    moving = moving_fraction(track, frame_t_ns)
    if moving < MIN_MOVING_FRACTION:
        return LatencyEstimate(0.0, "none", f"too little motion to estimate the camera latency (the arm moves at "
                                            f"{moving:.0%} of the frames); using 0 (pass --camera-latency-ms)")
    max_ns = int(max_latency_s * 1e9)
    usable = frame_t_ns - max_ns >= track.t_ns[0]
    seen = {}
    for part, (idx, t, q) in poses.items():
        idx, t, q = np.asarray(idx), np.asarray(t, dtype=np.float64), np.asarray(q, dtype=np.float64)
        ok = usable[idx] & np.isfinite(q).all(axis=1) & np.isfinite(t).all(axis=1)
        seen[part] = {int(i): (tt, qq) for i, tt, qq in zip(idx[ok], t[ok], q[ok])}
    names = sorted(seen)
    pairs = []  # (frame indices, features) of every pair of parts seen together often enough
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            common = sorted(set(seen[a]) & set(seen[b]))
            if len(common) < MIN_PAIR_FRAMES:
                continue
            at, aq = (np.array(v) for v in zip(*(seen[a][k] for k in common)))
            bt, bq = (np.array(v) for v in zip(*(seen[b][k] for k in common)))
            y = _relative_features(at, aq, bt, bq)
            pairs.append((np.array(common), y - y.mean(axis=0)))
    coarse = np.arange(0, max_ns + 1, 10_000_000, dtype=np.float64)
    n_joints = track.values.shape[1]
    q_coarse = [track.at(frame_t_ns - d)[0] for d in coarse]
    explained = []  # (pair, joint) whose relative pose one joint explains
    for p_i, (idx, y) in enumerate(pairs):
        total = float(np.sum(y * y))
        if total <= 0:
            continue
        fits = sorted((min(_sse(q[idx, j], y) for q in q_coarse) / total, j) for j in range(n_joints)
                      if np.ptp(q_coarse[0][idx, j]) >= MIN_JOINT_RANGE)
        # one joint explains it, and far better than any other (not joints that happen to move together)
        if fits and fits[0][0] <= 1 - MIN_EXPLAINED and (len(fits) == 1 or fits[1][0] > 10 * fits[0][0]):
            explained.append((p_i, fits[0][1]))
    if not explained:
        return LatencyEstimate(0.0, "none", "no pair of parts seen together moves by one commanded joint alone, "
                                            "so the camera latency cannot be estimated; using 0 (pass "
                                            "--camera-latency-ms)")

    keep: list[np.ndarray | None] = [None] * len(explained)  # the rows each pair is scored on

    def cost(latency_ns: float) -> float:
        q = track.at(frame_t_ns - latency_ns)[0]
        sse, dof = 0.0, 0
        for k, (p_i, j) in enumerate(explained):
            idx, y = pairs[p_i]
            rows = keep[k]
            if rows is not None:
                idx, y = idx[rows], y[rows]
            sse += _sse(q[idx, j], y)
            dof += y.size
        return sse / max(dof, 1)

    costs = np.array([cost(t) for t in coarse])
    # a pose flipped along the line of sight is an outlier of tens of mm: score the offset on the
    # rows within three times the median residual of the first search's best offset, and search again
    q_best = track.at(frame_t_ns - float(coarse[int(np.argmin(costs))]))[0]
    for k, (p_i, j) in enumerate(explained):
        idx, y = pairs[p_i]
        basis = _basis(q_best[idx, j])
        coef, *_ = np.linalg.lstsq(basis, y, rcond=1e-10)
        r = np.linalg.norm(y - basis @ coef, axis=1)
        keep[k] = r <= 3 * float(np.median(r))
    costs = np.array([cost(t) for t in coarse])
    best = float(coarse[int(np.argmin(costs))])
    fine = np.arange(max(0.0, best - 10e6), min(float(max_ns), best + 10e6) + 1, 1e6)
    fine_costs = np.array([cost(t) for t in fine])
    k = int(np.argmin(fine_costs))
    latency = float(fine[k])
    if 0 < k < len(fine) - 1:  # the parabola through the minimum and its neighbours
        c0, c1, c2 = fine_costs[k - 1:k + 2]
        denom = c0 - 2 * c1 + c2
        if denom > 0:
            latency += 0.5 * (c0 - c2) / denom * 1e6
    return LatencyEstimate(latency * 1e-9, "estimated", residual_m=float(np.sqrt(cost(latency))),
                           residual_at_zero_m=float(np.sqrt(costs[0])))
