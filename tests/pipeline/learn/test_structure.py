from __future__ import annotations

import math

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


def test_no_valid_tree_names_the_missing_link_not_a_valid_model() -> None:
    """Issue 14: the message blamed wrist-tool (valid) while forearm-wrist missed its threshold by 0.1 deg."""
    parts = ["cam", "forearm", "wrist", "tool"]
    cands = [c("cam", "forearm", (), 0.01), c("wrist", "tool", (), 0.001),
             Candidate("forearm", "wrist", ("j5",), 0.02, TR + math.radians(0.1), False),
             c("cam", "wrist", (), 0.4)]
    with pytest.raises(NoValidTreeError) as info:
        select_tree(cands, parts, root="cam", theta_t=TT, theta_r=TR)
    text = str(info.value)
    assert "the missing link is forearm-wrist" in text and "misses the rotation threshold" in text
    assert "45.1 deg" in text and "45.0 deg" in text and "wrist-tool" not in text.split("missing link")[1]


def test_no_valid_candidate_at_all_and_zero_thresholds_give_a_message_not_zerodivision() -> None:
    """Issue 14: ZeroDivisionError in structure._explain when no candidate is valid."""
    cands = [Candidate("r", "p", (), 0.2, 0.1, False), Candidate("p", "q", ("j",), 0.3, 0.0, False)]
    for theta_t, theta_r in ((TT, TR), (0.0, 0.0)):
        with pytest.raises(NoValidTreeError, match="none of the 2 candidate models is valid; the missing link is"):
            select_tree(cands, ["r", "p", "q"], root="r", theta_t=theta_t, theta_r=theta_r)
    with pytest.raises(NoValidTreeError, match="there are no candidate models"):
        select_tree([], ["r", "p"], root="r", theta_t=TT, theta_r=TR)


def point(a: str, b: str, actions: tuple[str, ...], et: float) -> Candidate:
    """A translation-only candidate: b is seen as positions only (no rotation error)."""
    return Candidate(a, b, actions, et, math.nan, valid=et < TT, translation_only=True)


def test_position_only_parts_hang_as_leaves_from_their_best_model() -> None:
    parts = ["cam", "base", "upper", "tip"]
    cands = [c("cam", "base", (), 0.01), c("base", "upper", ("a1",), 0.02),
             point("cam", "tip", ("a1", "a2"), 0.01), point("upper", "tip", ("a2",), 0.03),
             point("base", "tip", ("a1",), 0.4)]
    tree = select_tree(cands, parts, root="cam", theta_t=TT, theta_r=TR, leaves=["tip"])
    got = {(e.parent, e.child, e.candidate.actions, e.inverted) for e in tree.edges}
    assert got == {("cam", "base", (), False), ("base", "upper", ("a1",), False), ("upper", "tip", ("a2",), False)}
    assert tree.layer == 1
    # a point never carries another part: a model that would hang upper from the tip is not used
    only = [c("cam", "base", (), 0.01), point("cam", "tip", ("a1",), 0.01), c("tip", "upper", (), 0.01)]
    with pytest.raises(NoValidTreeError, match="no valid spanning tree"):
        select_tree(only, parts, root="cam", theta_t=TT, theta_r=TR, leaves=["tip"])


def test_roots_and_lone_parts_are_one_line_errors() -> None:
    from pipeline.errors import BodySchemaError

    with pytest.raises(BodySchemaError, match="root part 'tip' is seen as positions only"):
        select_tree([point("cam", "tip", (), 0.01)], ["cam", "tip"], root="tip", theta_t=TT, theta_r=TR,
                    leaves=["tip"])
    with pytest.raises(BodySchemaError, match="nothing to connect: the only body part is 'cam'"):
        select_tree([], ["cam"], root="cam", theta_t=TT, theta_r=TR)
