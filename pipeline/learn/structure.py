"""Structure search (paper section 3.2): the body schema as a spanning tree of valid local models.

Search by complexity layers: the first layer k at which the valid models of complexity <= k
connect every body part, and within it a minimum spanning tree (Kruskal) on the key
(complexity, e_t / theta_t + e_r / theta_r), so a simpler valid model always wins (the intent of
the paper's Eq. 8). Ties are broken by part and action names, so the result is deterministic.

Parts seen as positions only (`leaves`) have no frame of their own to hang anything from: the tree
spans the other parts (Kruskal as above), and each position-only part hangs as a leaf from the part
of its best valid translation-only model (which is fitted in that part's frame); no better tree with
leaves there exists, since a leaf's edge does not interact with the rest of the tree.
"""
from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from pipeline.errors import BodySchemaError


@dataclass(frozen=True)
class Candidate:
    """A fitted local model between parts `a` and `b` (fitted as Z_a->b) on `actions`."""

    a: str
    b: str
    actions: tuple[str, ...]
    error_t: float  # held-out translational error, metres
    error_r: float  # held-out rotational error, radians
    valid: bool
    index: int = -1  # position in the candidate table
    translation_only: bool = False  # b is seen as positions only: the model predicts b's origin in a

    @property
    def complexity(self) -> int:
        return len(self.actions)


@dataclass(frozen=True)
class TreeEdge:
    parent: str
    child: str
    candidate: Candidate
    inverted: bool  # the tree uses Z_child->parent's inverse: the model was fitted as Z_b->a


@dataclass(frozen=True)
class Tree:
    root: str
    layer: int
    edges: tuple[TreeEdge, ...]  # in breadth-first order from the root

    def path_to_root(self, part: str) -> list[TreeEdge]:
        by_child = {e.child: e for e in self.edges}
        out = []
        while part != self.root:
            edge = by_child[part]
            out.append(edge)
            part = edge.parent
        return out[::-1]

    def actions_between(self, a: str, b: str) -> set[str]:
        """Actions on the tree path between two parts (symmetric difference of root paths)."""
        pa = {id(e): e for e in self.path_to_root(a)}
        pb = {id(e): e for e in self.path_to_root(b)}
        shared = pa.keys() & pb.keys()
        acts: set[str] = set()
        for key, e in list(pa.items()) + list(pb.items()):
            if key not in shared:
                acts |= set(e.candidate.actions)
        return acts


class NoValidTreeError(BodySchemaError):
    """No layer's valid models connect every part: the model does not fit the data."""


def candidates_from_rows(rows: Sequence[Mapping[str, Any]]) -> list[Candidate]:
    """Candidates from the rows of a candidate table (``part_a``, ``part_b``, ``actions``, ``error_t``,
    ``error_r``, ``valid``), indexed by row."""
    return [Candidate(r["part_a"], r["part_b"], tuple(r["actions"]), r["error_t"], r["error_r"], r["valid"], i,
                      bool(r.get("translation_only") or False))
            for i, r in enumerate(rows)]


def score(c: Candidate, theta_t: float, theta_r: float) -> float:
    """``e_t / theta_t + e_r / theta_r`` (the translation alone for a translation-only model)."""
    return _ratio(c.error_t, theta_t) + (0.0 if c.translation_only else _ratio(c.error_r, theta_r))


def sort_key(c: Candidate, theta_t: float, theta_r: float) -> tuple[int, float, str, str, tuple[str, ...]]:
    return (c.complexity, score(c, theta_t, theta_r), min(c.a, c.b), max(c.a, c.b), c.actions)


class _UnionFind:
    def __init__(self, items: Sequence[str]) -> None:
        self.parent = {x: x for x in items}

    def find(self, x: str) -> str:
        while self.parent[x] != x:
            self.parent[x] = self.parent[self.parent[x]]
            x = self.parent[x]
        return x

    def union(self, a: str, b: str) -> bool:
        ra, rb = self.find(a), self.find(b)
        if ra == rb:
            return False
        self.parent[max(ra, rb)] = min(ra, rb)
        return True


def select_tree(candidates: Sequence[Candidate], parts: Sequence[str], *, root: str, theta_t: float,
                theta_r: float, max_layer: int | None = None, leaves: Sequence[str] = ()) -> Tree:
    """The spanning tree of the first complexity layer whose valid models connect all `parts`;
    `leaves`: parts seen as positions only, which hang from the part their model is fitted in."""
    if root not in parts:
        raise BodySchemaError(f"root part {root!r} is not among the parts ({', '.join(parts)})")
    hanging = set(leaves) & set(parts)
    if root in hanging:
        raise BodySchemaError(f"root part {root!r} is seen as positions only: nothing can hang from it; choose "
                              "a part whose orientation is observed (the camera, by default)")
    if len(parts) < 2:
        raise BodySchemaError(f"nothing to connect: the only body part is {parts[0]!r}")
    trunk = [p for p in parts if p not in hanging]
    valid = sorted((c for c in candidates if c.valid), key=lambda c: sort_key(c, theta_t, theta_r))
    top = max((c.complexity for c in candidates), default=0) if max_layer is None else max_layer
    for layer in range(top + 1):
        uf = _UnionFind(trunk)
        chosen: list[Candidate] = []
        hung: dict[str, Candidate] = {}
        for c in valid:
            if c.complexity > layer:
                break
            if c.b in hanging:
                if c.a in uf.parent and c.b not in hung:
                    hung[c.b] = c  # the best one: `valid` is sorted
            elif c.a in uf.parent and c.b in uf.parent and uf.union(c.a, c.b):
                chosen.append(c)
        if len(chosen) == len(trunk) - 1 and len(hung) == len(hanging):
            return Tree(root, layer, _orient(chosen + [hung[p] for p in sorted(hung)], root))
    raise NoValidTreeError(_explain(candidates, parts, theta_t, theta_r, hanging, root=root))


def _orient(chosen: list[Candidate], root: str) -> tuple[TreeEdge, ...]:
    adjacent: dict[str, list[Candidate]] = {}
    for c in chosen:
        adjacent.setdefault(c.a, []).append(c)
        adjacent.setdefault(c.b, []).append(c)
    edges: list[TreeEdge] = []
    seen = {root}
    frontier = [root]
    while frontier:
        nxt = []
        for parent in frontier:
            for c in sorted(adjacent.get(parent, []), key=lambda c: (c.a, c.b, c.actions)):
                child = c.b if c.a == parent else c.a
                if child in seen:
                    continue
                seen.add(child)
                edges.append(TreeEdge(parent, child, c, inverted=c.a != parent))
                nxt.append(child)
        frontier = nxt
    return tuple(edges)


def complexity_shortfall(candidates: Sequence[Candidate], theta_t: float, theta_r: float, *,
                         root: str | None = None) -> dict[str, list[tuple[int, float, float]]]:
    """Parts that seem to depend on more actions than the candidates' largest complexity ``K`` holds:
    no valid candidate touches them, and the best held-out score of their candidates falls by a third
    or more with every action added up to ``K``, each complexity's best on a superset of the last one's
    actions (so an action more would likely help), and some action is in no candidate yet. Per part: ``(complexity, error_t, error_r)`` of the best candidate
    of each complexity. One observed part behind many joints (a board on a 7-joint arm) is the case."""
    top = max((c.complexity for c in candidates), default=0)
    if top == 0 or top >= len({a for c in candidates for a in c.actions}):
        return {}  # every action is in a candidate already: more cannot be allowed
    touching: dict[str, list[Candidate]] = {}
    for c in candidates:
        touching.setdefault(c.a, []).append(c)
        touching.setdefault(c.b, []).append(c)
    out = {}
    for part, cands in touching.items():
        if part == root or any(c.valid for c in cands):
            continue
        best: dict[int, Candidate] = {}
        for c in cands:
            if math.isfinite(score(c, theta_t, theta_r)) and (
                    c.complexity not in best or score(c, theta_t, theta_r) < score(best[c.complexity], theta_t, theta_r)):
                best[c.complexity] = c
        if len(best) != top + 1:
            continue
        chain = [best[k] for k in range(top + 1)]
        # each action added at least a third better: still falling, not levelled out at the noise
        falling = all(score(b, theta_t, theta_r) < _STILL_FALLING * score(a, theta_t, theta_r)
                      for a, b in zip(chain, chain[1:]))
        nested = all(set(a.actions) < set(b.actions) for a, b in zip(chain, chain[1:]))
        if falling and nested:
            out[part] = [(c.complexity, c.error_t, c.error_r) for c in chain]
    return out


def _fixes(needed: int) -> str:
    from pipeline.learn.kinematic import MAX_CHAIN_JOINTS

    gp = (f" (Gaussian processes: the kinematic chain models stop at {MAX_CHAIN_JOINTS} joints)"
          if needed > MAX_CHAIN_JOINTS else " (kinematic chains and Gaussian processes)")
    return (f"fit again with --max-complexity {needed}{gp}, or observe a part between its joints (another marker), "
            "or, with the arm's URDF, calibrate it instead of learning its structure (`pipeline calibrate --urdf`, "
            "where available)")


_STILL_FALLING = 2 / 3


def shortfall_hint(part: str, trend: list[tuple[int, float, float]], theta_t: float) -> str:
    """The shortfall of one part in words, with the fixes."""
    top = trend[-1][0]
    errors = ", ".join(f"{_mm(t)} ({k} action{'s' if k != 1 else ''})" for k, t, _ in trend)
    return (f"{part} seems to depend on more actions than --max-complexity {top} allows: its best model gets better "
            f"with every action added ({errors}; threshold {_mm(theta_t)}) and is still not valid; {_fixes(top + 1)}")


def more_actions_hint(part: str, movers: Sequence[str], max_complexity: int) -> str:
    """A part that every pair shows moved by more actions than the maximum complexity, in words."""
    return (f"{part} is moved by {len(movers)} actions ({', '.join(movers)}) in every pair it forms, more than "
            f"--max-complexity {max_complexity} allows: no candidate can be its model (and with --theta auto the "
            f"misfit inflates the thresholds); {_fixes(len(movers))}")


def _explain(candidates: Sequence[Candidate], parts: Sequence[str], theta_t: float, theta_r: float,
             hanging: set[str] | None = None, *, root: str | None = None) -> str:
    """Why no tree spans the parts: the groups the valid models connect, and the missing link, the
    best invalid model that would join the smallest group to the rest, with the threshold it missed."""
    if not candidates:
        return "no valid spanning tree: there are no candidate models (too few steps, or no part seen twice?)"
    hanging = hanging or set()
    valid = [c for c in candidates if c.valid]
    uf = _UnionFind(parts)
    joined: set[str] = set()
    for c in valid:  # a position-only part joins the group of one parent, never links two groups
        if c.a in uf.parent and c.b in uf.parent and c.b not in joined:
            uf.union(c.a, c.b)
            if c.b in hanging:
                joined.add(c.b)
    groups: dict[str, list[str]] = {}
    for p in parts:
        groups.setdefault(uf.find(p), []).append(p)
    isolated: list[list[str]] = [g for g in groups.values() if len(g) < len(parts)]
    group: list[str] = min(isolated, key=len) if isolated else list(parts)
    smallest = set(group)

    def score_of(c: Candidate) -> float:
        return score(c, theta_t, theta_r)

    links = [c for c in candidates if not c.valid and ((c.a in smallest) != (c.b in smallest))
             and c.a in uf.parent and c.b in uf.parent]
    best = min(links, key=lambda c: (score_of(c), c.complexity, c.a, c.b, c.actions), default=None)
    if not valid:
        msg = f"no valid spanning tree: none of the {len(candidates)} candidate models is valid; "
    else:
        msg = (f"no valid spanning tree: the valid local models leave {len(groups)} groups of parts unconnected "
               f"({'; '.join(', '.join(g) for g in groups.values())}); ")
    if best is not None:
        missed = [w for w, ok in (("translation", best.error_t <= theta_t),
                                  ("rotation", best.translation_only or best.error_r <= theta_r)) if not ok]
        why = f"it misses the {' and the '.join(missed)} threshold" if missed else "too few training samples"
        errors = _mm(best.error_t) if best.translation_only else f"{_mm(best.error_t)} / {_deg(best.error_r)}"
        msg += (f"the missing link is {best.a}-{best.b}: its best model, on [{', '.join(best.actions)}], has errors "
                f"{errors} ({why}) against thresholds {_mm(theta_t)} / {_deg(theta_r)}; ")
    shortfall = complexity_shortfall(candidates, theta_t, theta_r, root=root)
    if shortfall:
        part = next((p for p in group if p in shortfall), next(iter(shortfall)))
        return msg + shortfall_hint(part, shortfall[part], theta_t)
    return msg + "revisit the thresholds (--theta), the maximum complexity, or the log's visibility"


def _ratio(error: float, theta: float) -> float:
    if not math.isfinite(error):
        return math.inf
    return error / theta if theta > 0 else (0.0 if error == 0 else math.inf)


def _mm(m: float) -> str:
    """Millimetres, with the digits a sub-millimetre value needs."""
    if not math.isfinite(m):
        return "no held-out error"
    return f"{m * 1e3:.0f} mm" if m >= 1e-3 else f"{m * 1e3:.2g} mm"


def _deg(rad: float) -> str:
    if not math.isfinite(rad):
        return "no held-out error"
    d = math.degrees(rad)
    return f"{d:.1f} deg" if d >= 0.1 else f"{d:.2g} deg"
