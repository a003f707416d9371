"""The body schema's graph stays legible with many parts: no text overlaps other text, nothing
falls outside the figure, and the text is not shrunk below legible on the page."""
from __future__ import annotations

import itertools

import numpy as np
import pytest
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.text import Text

from pipeline.report.figures import (
    PAGE_WIDTH_IN,
    GraphEdge,
    graph_is_wide,
    graph_layout,
    schema_graph_figure,
    schema_graph_svg,
)

ROOT = "camera_optical"
JOINTS = ("shoulder_yaw", "shoulder_pitch", "elbow_pitch", "wrist_pitch", "wrist_roll", "tool_roll")
PARTS = [f"marker_{k}" for k in range(3, 28)]  # 25 parts, each marker a part of its own


def star_and_branches(seed: int = 0) -> list[GraphEdge]:
    """Ten parts on the camera, the others hung on random earlier ones, with zero to two actions each."""
    rng = np.random.default_rng(seed)
    placed = [ROOT]
    edges = []
    for k, part in enumerate(PARTS):
        parent = ROOT if k < 10 else placed[int(rng.integers(1, len(placed)))]
        actions = () if rng.random() < 0.3 else tuple(rng.choice(JOINTS, size=int(rng.integers(1, 3)), replace=False))
        edges.append(GraphEdge(parent, part, tuple(str(a) for a in actions)))
        placed.append(part)
    return edges


def chain() -> list[GraphEdge]:
    return [GraphEdge(([ROOT] + PARTS)[k], PARTS[k], (JOINTS[k % 6],)) for k in range(len(PARTS))]


def text_boxes(fig: Figure) -> list[tuple[str, np.ndarray]]:
    """Every visible text of the figure's axes with its box (x0, y0, x1, y1) in pixels, the box drawn
    around it included."""
    FigureCanvasAgg(fig).draw()
    renderer = fig.canvas.get_renderer()  # type: ignore[attr-defined]
    out = []
    for t in fig.axes[0].findobj(Text):
        if not t.get_visible() or not t.get_text() or t.axes is None:
            continue
        patch = t.get_bbox_patch()
        box = (patch.get_window_extent(renderer) if patch is not None else t.get_window_extent(renderer))
        out.append((t.get_text(), np.array([box.x0, box.y0, box.x1, box.y1])))
    return out


def overlapping(boxes: list[tuple[str, np.ndarray]]) -> list[tuple[str, str]]:
    return [(a, b) for (a, p), (b, q) in itertools.combinations(boxes, 2)
            if min(p[2], q[2]) - max(p[0], q[0]) > 0.5 and min(p[3], q[3]) - max(p[1], q[1]) > 0.5]


@pytest.mark.parametrize("edges", [star_and_branches(0), star_and_branches(1), chain()],
                         ids=["branches-0", "branches-1", "chain"])
def test_25_parts_no_label_overlaps_or_leaves_the_figure(edges: list[GraphEdge]) -> None:
    fig = schema_graph_figure(ROOT, PARTS, edges)
    boxes = text_boxes(fig)
    names = {text for text, _ in boxes}
    assert set(PARTS) | {ROOT} <= names  # every part is drawn, under its full name
    assert overlapping(boxes) == []
    # what the SVG shows (saved with bbox_inches="tight"): the figure grown to hold its artists
    shown = fig.get_tightbbox(fig.canvas.get_renderer()).transformed(fig.dpi_scale_trans)  # type: ignore[attr-defined]
    for text, (x0, y0, x1, y1) in boxes:
        assert x0 >= shown.x0 - 1 and y0 >= shown.y0 - 1 and x1 <= shown.x1 + 1 and y1 <= shown.y1 + 1, \
            f"{text!r} leaves the figure"
    # the layout itself holds every part and action: only the legend is beside it
    width, height = fig.get_size_inches() * fig.dpi
    legend = {t.get_text() for t in fig.axes[0].get_legend().get_texts()}
    for text, (x0, y0, x1, y1) in boxes:
        if text not in legend:
            assert x0 >= 0 and y0 >= 0 and x1 <= width and y1 <= height, f"{text!r} leaves the axes"


def test_a_deep_chain_grows_downwards_and_keeps_its_text_size() -> None:
    layout = graph_layout(ROOT, PARTS, chain())
    assert layout.vertical
    svg = schema_graph_svg("chain", ROOT, PARTS, chain())
    assert not graph_is_wide(svg)  # narrow enough for the page: shown at its own size
    fig = schema_graph_figure(ROOT, PARTS, chain())
    assert fig.get_size_inches()[0] < PAGE_WIDTH_IN


def test_a_graph_too_wide_for_the_page_scrolls_instead_of_shrinking() -> None:
    svg = schema_graph_svg("wide", ROOT, PARTS, star_and_branches(0))
    width_pt = float(svg.split('width="', 1)[1].split("pt", 1)[0])
    # shrunk into the page, its part names would be below 0.8 of their 9 pt: shown at its own size instead
    assert graph_is_wide(svg) == (width_pt > PAGE_WIDTH_IN / 0.8 * 72)


def test_the_paper_arm_stays_one_figure_without_overlaps() -> None:
    parts = ["base", "column", "upper_arm", "forearm", "wrist", "hand", "tool"]
    edges = [GraphEdge(ROOT, "base", ()), GraphEdge(ROOT, "column", ("shoulder_yaw",))] + [
        GraphEdge(a, b, (j,)) for a, b, j in zip(parts[1:], parts[2:], JOINTS[1:])]
    extra = [GraphEdge("hand", "tool", ("tool_roll",), note="#12 at 125")]
    fig = schema_graph_figure(ROOT, parts, edges, extra=extra, candidates={("base", "hand"): (1, 2)})
    assert overlapping(text_boxes(fig)) == []
    assert not graph_is_wide(schema_graph_svg("arm", ROOT, parts, edges, extra=extra))
