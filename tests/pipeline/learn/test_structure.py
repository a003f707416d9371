from __future__ import annotations

import pytest

from pipeline.learn.structure import Candidate, NoValidTreeError, select_tree

TT, TR = 0.15, 0.785


def c(a: str, b: str, actions: tuple[str, ...], et: float, er: float = 0.1) -> Candidate:
    return Candidate(a, b, actions, et, er, valid=et < TT and er < TR)


def test_hand_made_graph_chain() -> None:
    parts = ["cam", "base", "upper", "fore"]
    cands = [
        c("cam", "base", (), 0.01), c("cam", "upper", ("a1",), 0.02), c("base", "upper", ("a1",), 0.015),
        c("upper", "fore", ("a2",), 0.02), c("base", "fore", ("a1", "a2"), 0.03), c("cam", "fore", (), 0.5),
        c("base", "upper", (), 0.4), c("base", "upper", ("a1", "a2"), 0.012),
    ]
    tree = select_tree(cands, parts, root="cam", theta_t=TT, theta_r=TR)
    assert tree.layer == 1
    got = {(e.parent, e.child, e.candidate.actions) for e in tree.edges}
    # the lower-error one-action model wins over the two-action one with even lower error
    assert got == {("cam", "base", ()), ("base", "upper", ("a1",)), ("upper", "fore", ("a2",))}
    assert tree.actions_between("cam", "fore") == {"a1", "a2"}
    assert tree.actions_between("upper", "fore") == {"a2"}
    assert tree.actions_between("base", "base") == set()


def test_zero_error_edges_are_kept() -> None:
    """scipy's minimum_spanning_tree would drop zero-weight edges; ours must not."""
    tree = select_tree([c("x", "y", (), 0.0, 0.0), c("y", "z", (), 0.0, 0.0)], ["x", "y", "z"], root="x",
                       theta_t=TT, theta_r=TR)
    assert len(tree.edges) == 2


def test_edge_direction_is_inverted_where_needed() -> None:
    tree = select_tree([c("b", "a", ("j",), 0.01)], ["a", "b"], root="a", theta_t=TT, theta_r=TR)
    (edge,) = tree.edges
    assert (edge.parent, edge.child, edge.inverted) == ("a", "b", True)


def test_first_layer_that_connects() -> None:
    parts = ["r", "p", "q"]
    cands = [c("r", "p", (), 0.01), c("p", "q", ("j1", "j2"), 0.01), c("r", "q", ("j1",), 0.2)]
    tree = select_tree(cands, parts, root="r", theta_t=TT, theta_r=TR)
    assert tree.layer == 2 and {e.child for e in tree.edges} == {"p", "q"}


def test_ties_are_deterministic() -> None:
    parts = ["r", "p", "q"]
    cands = [c("r", "p", (), 0.01), c("r", "q", (), 0.01), c("p", "q", (), 0.01)]
    trees = {tuple((e.parent, e.child) for e in select_tree(list(order), parts, root="r", theta_t=TT, theta_r=TR).edges)
             for order in (cands, cands[::-1], [cands[1], cands[2], cands[0]])}
    assert len(trees) == 1


def test_no_valid_tree_says_what_to_revisit() -> None:
    cands = [c("r", "p", (), 0.01), c("p", "q", ("j",), 0.3)]
    with pytest.raises(NoValidTreeError, match=r"q.*300 mm.*thresholds 150 mm.*revisit the thresholds"):
        select_tree(cands, ["r", "p", "q"], root="r", theta_t=TT, theta_r=TR)
