"""The repair policy: which new candidates a failing tree edge gets, in which order, and which
remembered model replaces it.

New candidates for a failing edge are the action subsets of the excited joints up to
``max_complexity``, ordered by Jaccard proximity of ``{parts} | {actions}`` to the failing edge,
then lower complexity, then joints commanded next to the failing edge's first. Of the remembered
(history) models that reconnect the tree, the most proximate wins (then the simpler, then the older).
"""
from __future__ import annotations

import itertools
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

from pipeline.monitor.held import HeldModel, jaccard, tokens


@dataclass
class Repair:
    """New candidates for one failing tree edge, tried one at a time."""

    failing: int  # model id of the failing edge
    a: str
    b: str
    queue: list[tuple[str, ...]]  # action subsets in the order they are tried
    position: int = 0  # next subset to instantiate
    candidate: int | None = None  # model id in training
    tried: int = 0

    def next_subset(self) -> tuple[str, ...]:
        subset = self.queue[self.position % len(self.queue)]
        self.position += 1
        self.tried += 1
        return subset


def candidate_queue(failing: HeldModel, excited: Sequence[str], columns: Mapping[str, int],
                    max_complexity: int) -> list[tuple[str, ...]]:
    """Action subsets for the failing pair in the order they are tried (module docstring)."""
    subsets = [s for c in range(min(max_complexity, len(excited)) + 1) for s in itertools.combinations(excited, c)]
    ref = failing.tokens()
    own = [columns[j] for j in failing.actions]

    def distance(s: tuple[str, ...]) -> int:
        return sum(min((abs(columns[j] - k) for k in own), default=0) for j in s if j not in failing.actions)

    return sorted(subsets, key=lambda s: (-jaccard(ref, tokens(failing.a, failing.b, s)), len(s), distance(s),
                                          [columns[j] for j in s]))


def best_recall(failing: HeldModel, history: Sequence[HeldModel]) -> HeldModel:
    """The remembered model to recall for a failing edge (module docstring)."""
    return min(history, key=lambda m: (-jaccard(failing.tokens(), m.tokens()), len(m.actions), m.id))
