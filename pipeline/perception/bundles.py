"""Marker bundles learned from data: markers that move rigidly together are one body part.

A real robot's markers are stuck on its links with no layout file: their sizes are known, nothing
else. Seen one by one, each marker is a part of its own, seen in a fraction of the steps its link
is (a face of a cube faces the camera a quarter of the time), and the structure search and the
monitor starve. Markers on one link keep their relative pose whatever the joints do; markers on two
links do not. So:

1. `rigid_pairs`: for every two markers seen together often enough, the relative pose
   ``a_from_b`` of each shared step; the pair is rigid when most of those poses agree with their
   robust centre (rotation within ``max_rotation_deg``, distance between the markers within
   ``max_distance_m``; the distance is free of the markers' own rotation noise).
2. `learn_bundles`: the rigid pairs join markers into groups (greedily, the best-supported pairs
   first; markers a user named alike start in one group, markers named differently never join).
   Each group's marker poses in the part's frame (the lowest marker's) are estimated jointly over
   every step where two or more of them are seen, by iteratively re-weighted least squares
   (alternating the part's pose per step and each marker's pose in the part; observations far from
   the fit are down-weighted). A marker whose median leave-one-out residual stays above
   ``max_residual_m`` or ``max_residual_deg`` (a mistyped id, a marker on another link) is split off
   with a warning and becomes a part of its own.
3. `fuse_poses`: a part's pose per step from whichever of its markers are seen (for tag detections
   that carry poses only; camera frames are re-posed from all corners at once by the layout path).

Pure functions over ``(4, 4)`` camera-from-marker transforms; no file I/O.
"""
from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from pipeline.checks import check_fields
from pipeline.errors import ConfigError
from pipeline.transforms import invert, pose_errors, pose_from_matrix, rotation_angle

#: marker key -> step -> ``(4, 4)`` camera-from-marker transform
MarkerPoses = Mapping[str, Mapping[int, np.ndarray]]


@dataclass(frozen=True)
class BundleParams:
    """How rigid a pair of markers must look to be one part (see the module docstring)."""

    #: steps two markers must share to be judged (fewer: they stay apart unless joined through others)
    min_shared_steps: int = 4
    #: below this many shared steps every one of them must agree; from it on, a majority (below)
    majority_from_steps: int = 8
    #: a shared step agrees with the pair's centre when its relative rotation is within this ...
    max_rotation_deg: float = 10.0
    #: ... and the distance between the two markers within this (m)
    max_distance_m: float = 0.03
    #: a rigid pair: at least this fraction of its shared steps agree (flipped single-marker poses
    #: and depth outliers are the rest); two links a joint turns by a babbled angle agree far less often
    min_agreement: float = 0.75
    #: ... and so must this fraction of every quarter of them, in time order: a joint blocked for part
    #: of the log holds two links rigid then, but not over the whole log
    min_agreement_per_quarter: float = 0.4
    #: a bundle's marker is split off when its median leave-one-out residual exceeds this (m) ...
    max_residual_m: float = 0.05
    #: ... or this (degrees)
    max_residual_deg: float = 10.0
    #: re-weighting rounds of the joint fit
    iterations: int = 8

    def __post_init__(self) -> None:
        for name in ("max_rotation_deg", "max_distance_m", "max_residual_m", "max_residual_deg"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ConfigError(f"bundle parameter {name} must be a positive number, got {value!r}")
        for name in ("min_agreement", "min_agreement_per_quarter"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and 0 < value <= 1):
                raise ConfigError(f"bundle parameter {name} must be in (0, 1], got {value!r}")
        for name in ("min_shared_steps", "majority_from_steps"):
            value = getattr(self, name)
            if not (isinstance(value, int) and value >= 2):
                raise ConfigError(f"bundle parameter {name} must be an integer >= 2, got {value!r}")
        check_fields(self, "bundle parameter")


@dataclass(frozen=True)
class PairEvidence:
    """What the shared steps of two markers say: `a_from_b` ``(4, 4)`` their robust relative pose."""

    a: str
    b: str
    shared_steps: int
    agreement: float  # fraction of the shared steps that agree with the centre
    worst_quarter: float  # the least agreement of the four time-ordered quarters of the shared steps
    a_from_b: np.ndarray = field(repr=False)

    def rigid(self, params: BundleParams) -> bool:
        if self.shared_steps < params.min_shared_steps:
            return False
        if self.shared_steps < params.majority_from_steps:
            return self.agreement == 1.0
        return self.agreement >= params.min_agreement and self.worst_quarter >= params.min_agreement_per_quarter


@dataclass(frozen=True)
class MarkerFit:
    """One marker of a learned bundle: its pose in the part's frame and how well it fits there."""

    key: str
    part_from_marker: np.ndarray = field(repr=False)  # (4, 4)
    #: median over the steps where it and another marker of its part are seen: its observed pose
    #: against the pose the part's other markers give it (None: never seen with another)
    residual_m: float | None
    residual_deg: float | None
    shared_steps: int  # steps seen together with at least one other marker of its part


@dataclass(frozen=True)
class Bundle:
    """A body part made of markers; its frame has its first marker's (the lowest key's) orientation
    and lies at the centre of its markers."""

    name: str
    markers: tuple[MarkerFit, ...]

    @property
    def keys(self) -> tuple[str, ...]:
        return tuple(m.key for m in self.markers)


@dataclass(frozen=True)
class BundleResult:
    bundles: tuple[Bundle, ...]  # every marker is in exactly one (a single marker is a bundle of one)
    warnings: tuple[str, ...]  # one line each: markers split off, named markers never seen


def _angle_deg(r: np.ndarray) -> np.ndarray:
    """Rotation angles (degrees) of a ``(..., 3, 3)`` batch."""
    return np.degrees(rotation_angle(r))


def _mean_rotation(r: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Weighted chordal mean of a ``(n, 3, 3)`` batch (the rotation nearest the weighted sum)."""
    return _project_rotations(np.einsum("n,nij->ij", w, r))


def _robust_centre(rel: np.ndarray, params: BundleParams) -> tuple[np.ndarray, np.ndarray]:
    """A ``(4, 4)`` centre of a ``(n, 4, 4)`` batch of relative poses and the ``(n,)`` mask of the
    poses that agree with it: started from the medoid in rotation, refined on the agreeing ones."""
    n = len(rel)
    pick = np.linspace(0, n - 1, min(n, 40)).round().astype(int)
    r = rel[pick, :3, :3]
    apart = _angle_deg(np.einsum("aji,bjk->abik", r, r))
    centre_r = rel[pick[int(np.argmin(np.minimum(apart, 3 * params.max_rotation_deg).sum(axis=1)))], :3, :3]
    dist = np.linalg.norm(rel[:, :3, 3], axis=1)
    agree = np.ones(n, dtype=bool)
    for _ in range(3):
        off_r = _angle_deg(np.einsum("ji,njk->nik", centre_r, rel[:, :3, :3]))
        close = off_r <= params.max_rotation_deg
        d0 = float(np.median(dist[close])) if close.any() else float(np.median(dist))
        agree = close & (np.abs(dist - d0) <= params.max_distance_m)
        if not agree.any():
            break
        centre_r = _mean_rotation(rel[agree, :3, :3], np.ones(int(agree.sum())))
    centre = np.eye(4)
    centre[:3, :3] = centre_r
    centre[:3, 3] = np.median(rel[agree, :3, 3], axis=0) if agree.any() else np.median(rel[:, :3, 3], axis=0)
    return centre, agree


def pair_evidence(a: str, b: str, poses: MarkerPoses, params: BundleParams) -> PairEvidence | None:
    """The evidence of the steps `a` and `b` share (None if they share fewer than two)."""
    steps = sorted(set(poses[a]) & set(poses[b]))
    if len(steps) < 2:
        return None
    ta = np.array([poses[a][s] for s in steps])
    tb = np.array([poses[b][s] for s in steps])
    rel = np.einsum("nij,njk->nik", invert(ta), tb)
    centre, agree = _robust_centre(rel, params)
    worst = min(float(q.mean()) for q in np.array_split(agree, 4) if len(q))
    return PairEvidence(a, b, len(steps), float(agree.mean()), worst, centre)


def rigid_pairs(poses: MarkerPoses, params: BundleParams) -> list[PairEvidence]:
    """Evidence of every pair of markers that share at least ``params.min_shared_steps`` steps."""
    keys = sorted(poses, key=_natural)
    seen = {k: set(poses[k]) for k in keys}
    out = []
    for i, a in enumerate(keys):
        for b in keys[i + 1:]:
            if len(seen[a] & seen[b]) < params.min_shared_steps:
                continue
            ev = pair_evidence(a, b, poses, params)
            if ev is not None:
                out.append(ev)
    return out


def _natural(name: str) -> tuple[object, ...]:
    import re

    return tuple((0, int(t)) if t.isdigit() else (1, t) for t in re.split(r"(\d+)", name))


def _average(poses: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Weighted mean pose of a ``(n, 4, 4)`` batch (chordal mean rotation, mean translation)."""
    return _pose_mean(poses, w, axis=0)


def _weights(err_m: np.ndarray, err_deg: np.ndarray, params: BundleParams) -> np.ndarray:
    """Huber-like weights of residuals: 1 within the tolerances, falling off beyond them."""
    u = np.maximum(err_m / params.max_residual_m, err_deg / params.max_residual_deg)
    return np.where(u <= 1.0, 1.0, 1.0 / np.maximum(u, 1e-12) ** 2)


def _errors(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Translation (m) and rotation (deg) differences of two ``(n, 4, 4)`` batches."""
    e_t, e_r = pose_errors(a, b)
    return e_t, np.degrees(e_r)


def _project_rotations(m: np.ndarray) -> np.ndarray:
    """The rotations nearest a ``(..., 3, 3)`` batch of weighted sums (chordal means)."""
    u, _, vt = np.linalg.svd(m)
    d = np.sign(np.linalg.det(u @ vt))
    fix = np.ones(m.shape[:-1])
    fix[..., 2] = d
    return (u * fix[..., None, :]) @ vt


def _pose_mean(est: np.ndarray, w: np.ndarray, axis: int) -> np.ndarray:
    """Weighted mean poses of ``est`` ``(..., 4, 4)`` along `axis` with weights `w` (shape of est[..., 0, 0]);
    rows whose weights sum to zero come out as identity rotations at the origin."""
    wr = np.moveaxis(w, axis, -1)
    er = np.moveaxis(est, axis, -3)
    total = wr.sum(axis=-1)
    out = np.broadcast_to(np.eye(4), (*total.shape, 4, 4)).copy()
    out[..., :3, :3] = _project_rotations(np.einsum("...n,...nij->...ij", wr, er[..., :3, :3]) + 1e-12 * np.eye(3))
    out[..., :3, 3] = np.einsum("...n,...ni->...i", wr, er[..., :3, 3]) / np.maximum(total, 1e-300)[..., None]
    return out


def fit_bundle(keys: Sequence[str], poses: MarkerPoses, initial: Mapping[str, np.ndarray],
               params: BundleParams) -> dict[str, MarkerFit]:
    """Each marker's pose in the frame of ``keys[0]`` by re-weighted least squares over the steps
    where two or more of `keys` are seen, from `initial` part-from-marker guesses; with its median
    leave-one-out residual (see `MarkerFit`)."""
    keys = list(keys)
    m = len(keys)
    steps = sorted({s for k in keys for s in poses[k]})
    seen = np.array([[s in poses[k] for k in keys] for s in steps], dtype=bool)
    keep = seen.sum(axis=1) >= 2
    steps = [s for s, ok in zip(steps, keep) if ok]
    seen = seen[keep]
    obs = np.broadcast_to(np.eye(4), (len(steps), m, 4, 4)).copy()
    for j, k in enumerate(keys):
        for i, s in enumerate(steps):
            if seen[i, j]:
                obs[i, j] = poses[k][s]
    part_from = np.array([initial[k] for k in keys], dtype=np.float64)
    part_from[0] = np.eye(4)
    w = seen.astype(np.float64)
    loo = np.broadcast_to(np.eye(4), (len(steps), m, 4, 4)).copy()
    others = (~np.eye(m, dtype=bool)).astype(np.float64)  # (k, j): marker j counts for k's leave-one-out
    for rounds in range(params.iterations + 1):
        est = obs @ invert(part_from)[None]  # (S, m, 4, 4) camera from part by each marker
        # the part's pose at each step from every marker but k: (S, k, 4, 4)
        w_loo = w[:, None, :] * others[None]
        loo = _pose_mean(np.broadcast_to(est[:, None], (len(steps), m, m, 4, 4)), w_loo, axis=2)
        has_loo = w_loo.sum(axis=2) > 0
        pred = loo @ part_from[None]
        e_t, e_r = _errors(pred, obs)
        if rounds == params.iterations:
            break
        valid = seen & has_loo
        w = np.where(valid, _weights(e_t, e_r, params), 0.0)
        marker_in_part = invert(loo) @ obs  # (S, m, 4, 4): each marker's pose in the part, by the others
        fitted = _pose_mean(marker_in_part, w, axis=0)
        part_from[1:] = np.where((w.sum(axis=0) > 0)[1:, None, None], fitted[1:], part_from[1:])
        w = np.where(seen, np.maximum(w, 1e-6 * seen), 0.0)
    valid = seen & has_loo
    out = {}
    for j, k in enumerate(keys):
        ok = valid[:, j]
        out[k] = MarkerFit(k, part_from[j], float(np.median(e_t[ok, j])) if ok.any() else None,
                           float(np.median(e_r[ok, j])) if ok.any() else None, int(ok.sum()))
    return out


def _initial(keys: Sequence[str], pairs: Mapping[frozenset[str], PairEvidence]) -> dict[str, np.ndarray]:
    """Part-from-marker guesses by walking the best-shared pairs out from ``keys[0]``."""
    guess = {keys[0]: np.eye(4)}
    frontier = [keys[0]]
    while frontier:
        a = frontier.pop(0)
        links = sorted(((ev, b) for b in keys if b not in guess
                        for ev in [pairs.get(frozenset((a, b)))] if ev is not None),
                       key=lambda eb: -eb[0].shared_steps * eb[0].agreement)
        for ev, b in links:
            if b in guess:
                continue
            a_from_b = ev.a_from_b if ev.a == a else invert(ev.a_from_b)
            guess[b] = guess[a] @ a_from_b
            frontier.append(b)
    for k in keys:  # a member joined only through a name, never seen with the others
        guess.setdefault(k, np.eye(4))
    return guess


def _verified(keys: Sequence[str], name: str, poses: MarkerPoses, pairs: Mapping[frozenset[str], PairEvidence],
              params: BundleParams) -> tuple[dict[str, MarkerFit], list[str], list[str]]:
    """Fit a group's bundle, splitting off its worst marker while any marker's residual is too large:
    the fits of the markers kept, the keys split off, and a warning for each."""
    ks = list(keys)
    out: list[str] = []
    warnings: list[str] = []

    def excess(f: MarkerFit) -> float:
        if f.residual_m is None or f.residual_deg is None:
            return math.inf
        return max(f.residual_m / params.max_residual_m, f.residual_deg / params.max_residual_deg)

    def drop(k: str, f: MarkerFit) -> None:
        why = "is never seen with the others" if f.residual_m is None else (
            f"does not move rigidly with them: residual {f.residual_m * 1e3:.0f} mm / {f.residual_deg:.1f} deg "
            f"(median of {f.shared_steps} steps; at most {params.max_residual_m * 1e3:.0f} mm / "
            f"{params.max_residual_deg:.0f} deg)")
        ks.remove(k)
        out.append(k)
        warnings.append(f"marker {k} left out of part {name!r} ({', '.join(ks)}): it {why}")

    # first the pairs' own word: a marker that more of the others it was judged against find not
    # rigid than rigid goes (a residual against a mean that includes the wrong marker blames the
    # right ones too)
    while len(ks) > 2:
        votes = {k: sum((1 if ev.rigid(params) else -1) for j in ks if j != k
                        for ev in [pairs.get(frozenset((k, j)))]
                        if ev is not None and ev.shared_steps >= params.min_shared_steps) for k in ks}
        worst = min(ks, key=lambda k: (votes[k], _natural(k)))
        if votes[worst] >= 0:
            break
        drop(worst, fit_bundle(ks, poses, _initial(ks, pairs), params)[worst])
    while len(ks) > 1:
        fits = fit_bundle(ks, poses, _initial(ks, pairs), params)
        worst = max(ks, key=lambda k: (excess(fits[k]), _natural(k)))
        if excess(fits[worst]) <= 1.0:
            return fits, out, warnings
        drop(worst, fits[worst])
    return {ks[0]: MarkerFit(ks[0], np.eye(4), None, None, 0)}, out, warnings


def learn_bundles(poses: MarkerPoses, *, names: Mapping[str, str] | None = None,
                  prefix_of: Mapping[str, str] | None = None, params: BundleParams | None = None) -> BundleResult:
    """Group the markers of `poses` (marker key -> step -> camera-from-marker) into rigid bundles.

    `names`: a user's part names of some markers (markers named alike are one bundle, checked first;
    markers named differently never join); an unnamed bundle is called after its lowest marker key
    through `prefix_of` (its frame has that marker's orientation). A named marker that is never seen
    gets a warning; a named marker that does not move with the others of its name is left out of
    that part with a warning (and joins the markers it does move with, if any); a marker that does
    not fit the bundle it joined by rigidity becomes a part of its own, with a warning.
    """
    params = params or BundleParams()
    names = {k: n for k, n in (names or {}).items()}
    keys = sorted(poses, key=_natural)
    warnings = [f"marker {k} is named {n!r} but never seen" for k, n in sorted(names.items(), key=lambda kv:
                                                                                 _natural(kv[0]))
                if k not in poses]
    evidence = rigid_pairs(poses, params)
    pairs = {frozenset((e.a, e.b)): e for e in evidence}
    by_name: dict[str, list[str]] = {}
    for k in keys:
        if k in names:
            by_name.setdefault(names[k], []).append(k)
    for name, ks in by_name.items():  # what the user said first: markers named alike that do not fit lose the name
        _, dropped, said = _verified(ks, name, poses, pairs, params)
        warnings += said
        for k in dropped:
            del names[k]

    group_of = {k: k for k in keys}
    members: dict[str, list[str]] = {k: [k] for k in keys}
    label: dict[str, str | None] = {k: names.get(k) for k in keys}

    def join(a: str, b: str) -> None:
        ga, gb = group_of[a], group_of[b]
        if ga == gb or (label[ga] is not None and label[gb] is not None and label[ga] != label[gb]):
            return
        for k in members[gb]:
            group_of[k] = ga
        members[ga] += members.pop(gb)
        label[ga] = label[ga] or label.pop(gb)

    for ks in by_name.values():
        kept = [k for k in ks if k in names]
        for k in kept[1:]:
            join(kept[0], k)
    for ev in sorted(evidence, key=lambda e: (-e.agreement * e.shared_steps, _natural(e.a), _natural(e.b))):
        if ev.rigid(params):
            join(ev.a, ev.b)

    bundles: list[Bundle] = []
    for group in members.values():
        ks = sorted(group, key=_natural)
        name = next((names[k] for k in ks if k in names), None) or _default_name(ks[0], prefix_of)
        fits, dropped, said = _verified(ks, name, poses, pairs, params)
        warnings += [f"{w}; it is a part of its own" for w in said]
        for k in dropped:
            bundles.append(Bundle(names.get(k) or _default_name(k, prefix_of), (MarkerFit(k, np.eye(4), None, None, 0),)))
        kept = [k for k in ks if k in fits]
        if len(kept) < len(ks) and names.get(kept[0]) is None:
            name = _default_name(kept[0], prefix_of)
        # the part's frame: its first marker's orientation at the centre of its markers (a pose seen
        # through any face then carries the least lever arm of that face's rotation error)
        centre = np.eye(4)
        centre[:3, 3] = np.mean([fits[k].part_from_marker[:3, 3] for k in kept], axis=0)
        shift = invert(centre)
        bundles.append(Bundle(name, tuple(dataclasses.replace(fits[k], part_from_marker=shift @ fits[k].part_from_marker)
                                          for k in kept)))
    bundles.sort(key=lambda b: _natural(b.markers[0].key))
    return BundleResult(tuple(bundles), tuple(warnings))


def _default_name(key: str, prefix_of: Mapping[str, str] | None) -> str:
    return (prefix_of or {}).get(key, key)


def fuse_poses(bundle: Bundle, poses: MarkerPoses, params: BundleParams | None = None
               ) -> dict[int, tuple[np.ndarray, int, float, float]]:
    """The bundle's camera-from-part pose per step from whichever of its markers are seen: step ->
    ``((4, 4), markers used, translation spread m, rotation spread rad)`` (spread: the RMS of the
    markers' disagreement, NaN from one marker). Markers that disagree with the majority by more
    than the residual tolerances are left out of that step."""
    params = params or BundleParams()
    steps = sorted({s for m in bundle.markers for s in poses[m.key]})
    out = {}
    for s in steps:
        ms = [m for m in bundle.markers if s in poses[m.key]]
        est = np.array([poses[m.key][s] @ invert(m.part_from_marker) for m in ms])
        w = np.ones(len(ms))
        for _ in range(3 if len(ms) > 2 else 1):
            c = _average(est, w + 1e-12)
            e_t, e_r = _errors(np.broadcast_to(c, est.shape), est)
            w = (_weights(e_t, e_r, params) >= 1.0).astype(float) if len(ms) > 2 else w
            if not w.any():
                w = np.ones(len(ms))
        c = _average(est, w + 1e-12)
        used = w > 0
        if used.sum() >= 2:
            e_t, e_r = _errors(np.broadcast_to(c, est[used].shape), est[used])
            spread_t, spread_r = float(np.sqrt(np.mean(e_t ** 2))), float(np.radians(np.sqrt(np.mean(e_r ** 2))))
        else:
            spread_t = spread_r = math.nan
        out[s] = (c, int(used.sum()), spread_t, spread_r)
    return out


def bundle_layout(result: BundleResult, *, dictionary: str, size_of: Mapping[str, float],
                  id_of: Mapping[str, int]) -> dict[str, object]:
    """The learned bundles as a ``fiducials.json`` layout (marker kind ``bundle`` for several markers),
    each marker with its residual; `id_of` and `size_of` give a marker key's id and side (m)."""
    parts = []
    for b in result.bundles:
        markers = []
        for m in b.markers:
            t, q = pose_from_matrix(m.part_from_marker)
            markers.append({"id": int(id_of[m.key]), "size": float(size_of[m.key]),
                            "part_from_marker": {"t": [round(float(v), 6) for v in t],
                                                 "q": [round(float(v), 8) for v in q]},
                            "residual_mm": None if m.residual_m is None else round(m.residual_m * 1e3, 2),
                            "residual_deg": None if m.residual_deg is None else round(m.residual_deg, 2),
                            "shared_steps": m.shared_steps})
        parts.append({"name": b.name, "kind": "bundle" if len(b.markers) > 1 else "marker", "markers": markers})
    return {"dictionary": dictionary, "marker_frame": "opencv-aruco", "learned": True, "parts": parts}


def marker_poses(observations: pa.Table, *, key_of: Mapping[str, str]) -> dict[str, dict[int, np.ndarray]]:
    """The oriented poses of an observations table (``contracts.OBSERVATIONS``) by marker key (part
    name -> key by `key_of`; parts not in it, and positions without orientation, are skipped)."""
    from pipeline.transforms import matrix_from_pose

    cols = {c: observations.column(c).to_numpy(zero_copy_only=False)
            for c in ("step", "tx", "ty", "tz", "qx", "qy", "qz", "qw")}
    parts = np.asarray(observations.column("part").to_pylist(), dtype=object)
    out: dict[str, dict[int, np.ndarray]] = {}
    oriented = np.isfinite(cols["qw"])
    for part, key in key_of.items():
        rows = np.flatnonzero((parts == part) & oriented)
        if not len(rows):
            continue
        T = matrix_from_pose(np.stack([cols[c][rows] for c in ("tx", "ty", "tz")], axis=1),
                             np.stack([cols[c][rows] for c in ("qx", "qy", "qz", "qw")], axis=1))
        out[key] = dict(zip(cols["step"][rows].tolist(), T))
    return out


def fused_observations(observations: pa.Table, result: BundleResult, *, key_of: Mapping[str, str],
                       params: BundleParams | None = None) -> pa.Table:
    """An observations table with each bundle's markers fused into one part pose per step
    (`fuse_poses`); rows of parts that are no marker key pass through unchanged."""
    from pipeline.io import contracts as C

    poses = marker_poses(observations, key_of=key_of)
    t_of = dict(zip(observations.column("step").to_pylist(), observations.column("t_ns").to_pylist()))
    keyed = set(key_of)
    parts = observations.column("part").to_pylist()
    keep = [p not in keyed for p in parts]
    rows: dict[str, list[object]] = {f.name: [v for v, ok in zip(observations.column(f.name).to_pylist(), keep) if ok]
                                     for f in C.OBSERVATIONS}
    for b in result.bundles:
        for step, (T, n, spread_t, spread_r) in fuse_poses(b, poses, params).items():
            t, q = pose_from_matrix(T)
            values = (step, t_of[step], b.name, *map(float, t), *map(float, q), n, math.nan,
                      spread_t / math.sqrt(n) if n > 1 else math.nan, spread_r / math.sqrt(n) if n > 1 else math.nan)
            for f, v in zip(C.OBSERVATIONS, values):
                rows[f.name].append(v)
    table = pa.table({f.name: pa.array(rows[f.name], type=f.type) for f in C.OBSERVATIONS}, schema=C.OBSERVATIONS)
    order = pc.sort_indices(table, sort_keys=[("step", "ascending"), ("part", "ascending")])
    return table.take(order)


def refine_on_corners(bundle: Bundle, poses: MarkerPoses, corners: Mapping[str, Mapping[int, np.ndarray]],
                      size_of: Mapping[str, float], K: np.ndarray, *, max_steps: int = 60) -> Bundle:
    """The bundle's marker poses refined on the markers' corners (camera frames): a bundle
    adjustment over up to `max_steps` evenly spread steps in which two or more of its markers are
    seen, the part's pose per step and each marker's pose in the part free (the first marker's held
    as the gauge), minimising the corners' reprojection error (robust: soft L1 at 1 px).

    `corners`: marker key -> step -> ``(4, 2)`` undistorted corner pixels (ArUco order); `size_of`:
    marker key -> side (m); `K` ``(3, 3)`` intrinsics. Pose-level fits leave each marker's depth
    error along its line of sight in the geometry; the corners hold it to the pixels."""
    from scipy.optimize import least_squares
    from scipy.sparse import lil_matrix
    from scipy.spatial.transform import Rotation

    from pipeline.perception.markers import square_corners

    keys = [m.key for m in bundle.markers]
    if len(keys) < 2:
        return bundle
    shared = sorted(s for s in {s for k in keys for s in corners.get(k, {})}
                    if sum(s in corners.get(k, {}) for k in keys) >= 2)
    if len(shared) < 3:
        return bundle
    shared = [shared[i] for i in np.linspace(0, len(shared) - 1, min(max_steps, len(shared))).round().astype(int)]
    start = fuse_poses(bundle, {k: {s: poses[k][s] for s in shared if s in poses[k]} for k in keys})
    shared = [s for s in shared if s in start]
    obs = [(i, j, np.asarray(corners[k][s], dtype=np.float64).reshape(4, 2))
           for i, s in enumerate(shared) for j, k in enumerate(keys) if s in corners.get(k, {})]
    if len(shared) < 3 or len(obs) < 2 * len(shared):
        return bundle
    obj = [square_corners(size_of[k]) for k in keys]
    n_s, n_m = len(shared), len(keys) - 1

    def pack(T: np.ndarray) -> np.ndarray:
        return np.concatenate([Rotation.from_matrix(T[:3, :3]).as_rotvec(), T[:3, 3]])

    def unpack(x: np.ndarray) -> np.ndarray:
        out = np.broadcast_to(np.eye(4), (len(x) // 6, 4, 4)).copy()
        v = x.reshape(-1, 6)
        out[:, :3, :3] = Rotation.from_rotvec(v[:, :3]).as_matrix()
        out[:, :3, 3] = v[:, 3:]
        return out

    gauge = bundle.markers[0].part_from_marker
    x0 = np.concatenate([*(pack(start[s][0]) for s in shared), *(pack(m.part_from_marker) for m in bundle.markers[1:])])
    steps_i = np.array([o[0] for o in obs])
    marker_j = np.array([o[1] for o in obs])
    seen = np.array([o[2] for o in obs])  # (n, 4, 2)
    obj_arr = np.array([obj[j] for j in marker_j])  # (n, 4, 3)

    def residuals(x: np.ndarray) -> np.ndarray:
        cam_from_part = unpack(x[:6 * n_s])
        part_from = np.concatenate([gauge[None], unpack(x[6 * n_s:])])
        T = cam_from_part[steps_i] @ part_from[marker_j]  # (n, 4, 4)
        p = np.einsum("nij,nkj->nki", T[:, :3, :3], obj_arr) + T[:, None, :3, 3]
        uv = np.einsum("ij,nkj->nki", K, p)
        with np.errstate(invalid="ignore", divide="ignore"):
            proj = uv[..., :2] / np.maximum(uv[..., 2:3], 1e-9)
        return (proj - seen).ravel()

    sparsity = lil_matrix((8 * len(obs), 6 * (n_s + n_m)), dtype=np.int8)
    for r, (i, j) in enumerate(zip(steps_i, marker_j)):
        sparsity[8 * r:8 * r + 8, 6 * i:6 * i + 6] = 1
        if j > 0:
            sparsity[8 * r:8 * r + 8, 6 * (n_s + j - 1):6 * (n_s + j)] = 1
    try:
        fit = least_squares(residuals, x0, jac_sparsity=sparsity, loss="soft_l1", f_scale=1.0, method="trf",
                            x_scale="jac", max_nfev=40)
    except (ValueError, np.linalg.LinAlgError):
        return bundle
    before, after = np.nanmedian(np.abs(residuals(x0))), np.nanmedian(np.abs(residuals(fit.x)))
    if not (np.all(np.isfinite(fit.x)) and after <= before):
        return bundle
    part_from = np.concatenate([gauge[None], unpack(fit.x[6 * n_s:])])
    centre = np.eye(4)
    centre[:3, 3] = part_from[:, :3, 3].mean(axis=0)
    shift = invert(centre)
    return Bundle(bundle.name, tuple(dataclasses.replace(m, part_from_marker=shift @ T)
                                     for m, T in zip(bundle.markers, part_from)))
