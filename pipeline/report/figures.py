"""The report's figures: matplotlib (no pyplot, no global state) rendered to inline SVG.

Pure functions: arrays and names in, an ``<svg>`` string out. Text stays text in the SVG
(``svg.fonttype: none``), which matplotlib escapes as XML; names are passed through `_plain` so a
``$`` in a part name is never read as mathtext. Ids in each SVG are salted with the figure's name,
so several figures inline in one page never share an id, and the output is deterministic.
"""
from __future__ import annotations

import enum
import io
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import matplotlib
import numpy as np
from matplotlib.figure import Figure
from matplotlib.lines import Line2D

from pipeline.report.html import Safe

COLOURS = {"tree": "#222222", "model": "#2ca02c", "failed": "#d62728", "new": "#1f77b4", "recalled": "#9467bd",
           "candidate": "#8c8c8c", "invalid": "#c8c8c8", "action": "#fdebd0", "fault": "#d62728",
           "repair": "#2ca02c", "detected": "#e6550d", "recovered": "#1f77b4"}


def _plain(text: object) -> str:
    """Text for matplotlib, never parsed as mathtext."""
    return str(text).replace("$", r"\$")


def svg_of(fig: Figure, name: str) -> Safe:
    """The figure as an inline ``<svg>`` element (no XML prolog, no date), ids salted with `name`."""
    buf = io.StringIO()
    with matplotlib.rc_context({"svg.fonttype": "none", "svg.hashsalt": f"report-{name}"}):
        fig.savefig(buf, format="svg", bbox_inches="tight", metadata={"Date": None, "Creator": None})
    text = buf.getvalue()
    return Safe(text[text.index("<svg"):])


# --- the Bayesian network -----------------------------------------------------------------------
class EdgeStyle(str, enum.Enum):
    TREE = "tree"  # a local model of the tree in use
    FAILED = "failed"  # a tree edge that stopped explaining the data
    NEW = "new"  # a newly learned replacement
    RECALLED = "recalled"  # a replacement recalled from the history of once-valid models


@dataclass(frozen=True)
class GraphEdge:
    parent: str
    child: str
    actions: tuple[str, ...]
    style: EdgeStyle = EdgeStyle.TREE
    note: str = ""  # shown beside the local model (e.g. "new at 125")


#: inches per unit of the graph's layout: every figure of the graph has the same scale, so its text
#: (in points) never grows or shrinks against the spacing of the nodes
GRAPH_INCH_PER_UNIT = 0.62
#: the page shows a figure up to about 11.5 inches wide, smaller if wider; the graph's legend takes
#: 2.3 of them
PAGE_WIDTH_IN = 11.5
#: widest graph laid out across (inches, without its legend): shrunk to fit the page, its text stays
#: above 0.8 of its size (7.2 pt for the part names); a wider one is laid out downwards if that is
#: narrower, and else shown at its own size in a frame that scrolls (`graph_is_wide`)
GRAPH_MAX_ACROSS_IN = (PAGE_WIDTH_IN / 0.8) - 2.3
_NODE_FONT = 9.0
_ACTION_FONT = 7.5
_CHAR_UNITS = 0.125 * _NODE_FONT / 9.0  # width of one character of a node label, in layout units
_ACTION_CHAR_UNITS = 0.125 * _ACTION_FONT / 9.0


def tree_grid(root: str, parts: Sequence[str], edges: Sequence[GraphEdge]) -> dict[str, tuple[int, float]]:
    """``(depth, row)`` of every part: depth in `edges` (a tree from `root`), leaves one row apart,
    a parent centred on its children. Parts the tree does not reach get a level of their own at the end."""
    children: dict[str, list[str]] = {}
    for e in edges:
        children.setdefault(e.parent, []).append(e.child)
    pos: dict[str, tuple[int, float]] = {}
    row = [0.0]

    def place(node: str, depth: int, seen: frozenset[str]) -> float:
        kids = [c for c in children.get(node, []) if c not in seen and c not in pos]
        if not kids:
            y = row[0]
            row[0] += 1.0
        else:
            ys = [place(c, depth + 1, seen | {node}) for c in kids]
            y = (min(ys) + max(ys)) / 2
        pos[node] = (depth, y)
        return y

    place(root, 0, frozenset())
    depth = max((d for d, _ in pos.values()), default=0) + 1
    for k, part in enumerate(p for p in parts if p not in pos):
        pos[part] = (depth, float(k))
    return pos


@dataclass(frozen=True)
class GraphLayout:
    """Where the graph's nodes go (layout units, `GRAPH_INCH_PER_UNIT` inches each) and which way
    the tree grows: ``vertical`` False, depth to the right (the paper's figures); True, depth
    downwards (a deep tree, e.g. a long chain of parts, that would not fit the page across)."""

    pos: Mapping[str, tuple[float, float]]
    vertical: bool


def graph_layout(root: str, parts: Sequence[str], edges: Sequence[GraphEdge]) -> GraphLayout:
    """The layout of the body schema's graph: spacing from the longest part name and the most
    actions on one edge, and the orientation: across if it is within `GRAPH_MAX_ACROSS_IN` or
    narrower than downwards, else downwards."""
    grid = tree_grid(root, parts, edges)
    longest = max((len(str(p)) for p in [root, *parts]), default=8)
    node = _CHAR_UNITS * longest + 0.35  # a node's box, across
    lines = max((len(e.actions) for e in edges), default=1)
    widest_action = max((len(a) for e in edges for a in e.actions), default=0)
    action = _ACTION_CHAR_UNITS * widest_action + 0.3
    levels = max(d for d, _ in grid.values()) + 1
    rows = max(r for _, r in grid.values()) + 1
    # across: a level holds a node and, between levels, the local model's dot with its actions below it
    dx_across = max(2.6, node + 1.1, action + 0.6)
    row_gap = 1.9 + 0.25 * max(0, lines - 1)  # room for the actions' box between rows
    # downwards: a column holds a node, or a dot (near its child) with its actions' box to its left
    dx_down = max(node + 0.5, 1.35 * action + 0.75, 2.2)
    level_gap = max(1.9, 0.45 * lines + 1.1)
    # a level after a part with many children is deeper: their edges converge on the parent, and
    # their dots go near the children (`schema_graph_figure`), where the edges are far enough apart
    fan: dict[str, int] = {}
    for e in edges:
        fan[e.parent] = fan.get(e.parent, 0) + 1
    fans = {d for p, (d, _) in grid.items() if fan.get(p, 0) > 2}
    across = np.cumsum([0.0] + [max(dx_across, 5.0) if d in fans else dx_across for d in range(levels - 1)])
    fans_down = {d for p, (d, _) in grid.items() if fan.get(p, 0) > 1}
    down = np.cumsum([0.0] + [max(level_gap, 2.8) if d in fans_down else level_gap for d in range(levels - 1)])
    across_in = (across[-1] + node + 2.0) * GRAPH_INCH_PER_UNIT
    down_in = ((rows - 1) * dx_down + node + 2.0) * GRAPH_INCH_PER_UNIT
    vertical = across_in > GRAPH_MAX_ACROSS_IN and down_in < across_in
    if vertical:
        return GraphLayout({k: (r * dx_down, -float(down[d])) for k, (d, r) in grid.items()}, True)
    return GraphLayout({k: (float(across[d]), -r * row_gap) for k, (d, r) in grid.items()}, False)


def graph_is_wide(svg: str) -> bool:
    """Whether a graph's SVG is wider than the page shows at its own size (it then scrolls)."""
    import re

    m = re.search(r'<svg[^>]*\swidth="([0-9.]+)pt"', svg)
    return m is not None and float(m.group(1)) > PAGE_WIDTH_IN / 0.8 * 72


def _bezier(p0: np.ndarray, p2: np.ndarray, bend: float, n: int = 40) -> np.ndarray:
    """A quadratic curve from p0 to p2 bulging by `bend` times their distance (upwards, or to the
    right, if it can)."""
    d = p2 - p0
    length = float(np.hypot(*d)) or 1.0
    perp = np.array([-d[1], d[0]]) / length
    if perp[1] < 0 or (perp[1] == 0 and perp[0] < 0):
        perp = -perp
    c = (p0 + p2) / 2 + bend * length * perp
    t = np.linspace(0, 1, n)[:, None]
    return (1 - t) ** 2 * p0 + 2 * (1 - t) * t * c + t**2 * p2


def schema_graph_figure(root: str, parts: Sequence[str], tree: Sequence[GraphEdge], *,
                        extra: Sequence[GraphEdge] = (),
                        candidates: Mapping[tuple[str, str], tuple[int, int]] | None = None,
                        title: str = "") -> Figure:
    """The body schema as a Bayesian network (the paper's Figs. 6, 10, 12), as a matplotlib figure.

    Body parts are boxes laid out by depth in `tree` (`graph_layout`: across, or downwards for a
    deep tree); each edge carries its local model (a green dot) with an arrow from a box naming the
    actions it depends on. `extra` edges (replacements) are drawn as arcs beside the edge they
    replace. `candidates` maps a pair of parts to (valid, total) candidate counts: pairs outside the
    tree are drawn as grey arcs, faded and dotted when none is valid. The figure's size grows with
    the graph at a fixed scale, so no text overlaps whatever the number of parts.
    """
    layout = graph_layout(root, parts, [*tree, *extra])
    pos = layout.pos
    xy = {k: np.array(v) for k, v in pos.items()}
    xs0 = [x for x, _ in pos.values()]
    ys0 = [y for _, y in pos.values()]
    fig = Figure(figsize=(2.0 + (max(xs0) - min(xs0) + 2.0) * GRAPH_INCH_PER_UNIT,
                          0.6 + (max(ys0) - min(ys0) + 1.6) * GRAPH_INCH_PER_UNIT))
    ax = fig.add_subplot()
    ax.set_axis_off()
    in_tree = {frozenset((e.parent, e.child)) for e in tree}
    fan: dict[str, int] = {}
    for e in tree:
        fan[e.parent] = fan.get(e.parent, 0) + 1
    extent = [np.array(v) for v in pos.values()]  # what the axes must show (text is not autoscaled)
    others = [(a, b, n_valid) for (a, b), (n_valid, _) in sorted((candidates or {}).items())
              if frozenset((a, b)) not in in_tree and a in xy and b in xy]
    fade = min(1.0, 3.0 / math.sqrt(max(len(others), 1)))  # many arcs: each fainter, together still grey
    for a, b, n_valid in others:
        curve = _bezier(xy[a], xy[b], 0.18)
        if n_valid:
            ax.plot(curve[:, 0], curve[:, 1], color=COLOURS["candidate"], lw=1.0, alpha=0.55 * fade, zorder=1)
        else:
            ax.plot(curve[:, 0], curve[:, 1], color=COLOURS["invalid"], lw=0.8, ls=":", alpha=0.6 * fade, zorder=1)
    for e, bend in [(e, 0.0) for e in tree] + [(e, 0.3) for e in extra]:
        if e.parent not in xy or e.child not in xy:
            continue
        colour = COLOURS[e.style.value] if e.style is not EdgeStyle.TREE else COLOURS["tree"]
        curve = _bezier(xy[e.parent], xy[e.child], bend)
        ax.plot(curve[:, 0], curve[:, 1], color=colour, lw=2.4 if e.style is not EdgeStyle.FAILED else 2.0,
                ls="--" if e.style is EdgeStyle.FAILED else "-", zorder=2)
        mid = curve[len(curve) // 2]
        near_child = bend == 0 and fan.get(e.parent, 0) > (1 if layout.vertical else 2)
        if near_child:
            # edges fanning out of one part converge on it: their dots go near the child, where
            # the edges are almost a row apart, just clear of the child's box
            d = xy[e.child] - xy[e.parent]
            along = abs(d[1]) if layout.vertical else abs(d[0])
            clear = 0.75 if layout.vertical else (_CHAR_UNITS * len(str(e.child)) + 0.35) / 2 + 0.55
            t = min(0.85, max(0.5, 1 - clear / along)) if along > 0 else 0.5
            mid = xy[e.parent] + t * d
        extent.append(mid)
        ax.plot([mid[0]], [mid[1]], "o", ms=9, color=COLOURS["model"] if e.style is EdgeStyle.TREE else colour,
                mec="white", zorder=4)
        # the actions in one box: below the dot (across) or left of it (downwards) for the tree's
        # edges, on the outer side of a replacement's arc
        outer = bend > 0
        if layout.vertical or near_child:
            # beside the dot: a fanning edge's dot is near its child, the next edge's almost a row away
            at, ha, va = mid + np.array([0.35 if outer else -0.35, 0.0]), "left" if outer else "right", "center"
        else:
            at, ha, va = mid + np.array([0.0, 0.62 if outer else -0.62]), "center", "center"
        if e.actions:
            extent.append(at + np.array([(0.3 + _ACTION_CHAR_UNITS * max(map(len, e.actions)))
                                         * (1 if ha == "left" else -1 if ha == "right" else 0), 0.0]))
            ax.annotate("", xy=mid, xytext=at, arrowprops={"arrowstyle": "->", "color": "#777", "lw": 0.9},
                        zorder=3)
            ax.text(at[0], at[1], _plain("\n".join(e.actions)), ha=ha, va=va, fontsize=_ACTION_FONT, zorder=5,
                    linespacing=1.15,
                    bbox={"boxstyle": "round,pad=0.25", "fc": COLOURS["action"], "ec": "#c58b3a", "lw": 0.8})
        if e.note:
            note_at = mid + (np.array([0.35, -0.45]) if layout.vertical else np.array([0.2, 0.0]))
            extent.append(note_at + np.array([_ACTION_CHAR_UNITS * len(e.note), 0.0]))
            ax.text(note_at[0], note_at[1], _plain(e.note), ha="left", va="center", fontsize=_ACTION_FONT,
                    color=colour, zorder=5)
    for part, (x, y) in pos.items():
        is_root = part == root
        ax.text(x, y, _plain(part), ha="center", va="center", fontsize=_NODE_FONT, zorder=6,
                bbox={"boxstyle": "round,pad=0.35", "fc": "#eef3fb" if not is_root else "#e8e8e8",
                      "ec": "#4c78a8" if not is_root else "#555", "lw": 1.2})
        half = (_CHAR_UNITS * len(str(part)) + 0.35) / 2
        extent += [np.array([x - half, y]), np.array([x + half, y])]
    xs = [x for x, _ in extent]
    ys = [y for _, y in extent]
    ax.set_xlim(min(xs) - 0.4, max(xs) + 0.4)
    ax.set_ylim(min(ys) - 0.5, max(ys) + 0.6)
    # the axes at the layout's scale: a unit is GRAPH_INCH_PER_UNIT inches both ways
    width_in = (max(xs) - min(xs) + 0.8) * GRAPH_INCH_PER_UNIT
    height_in = (max(ys) - min(ys) + 1.1) * GRAPH_INCH_PER_UNIT
    fig.set_size_inches(width_in + 0.2, height_in + 0.2)
    ax.set_position((0.1 / (width_in + 0.2), 0.1 / (height_in + 0.2), width_in / (width_in + 0.2),
                     height_in / (height_in + 0.2)))
    handles = [Line2D([], [], color=COLOURS["tree"], lw=2.4, label="local model in the tree"),
               Line2D([], [], marker="o", ls="", color=COLOURS["model"], label="local model"),
               Line2D([], [], marker="s", ls="", mfc=COLOURS["action"], mec="#c58b3a", label="action (joint command)")]
    styles = {e.style for e in (*tree, *extra)}
    for style, label in ((EdgeStyle.FAILED, "mismatching (failed)"), (EdgeStyle.NEW, "new replacement"),
                         (EdgeStyle.RECALLED, "recalled from history")):
        if style in styles:
            handles.append(Line2D([], [], color=COLOURS[style.value], lw=2.2,
                                  ls="--" if style is EdgeStyle.FAILED else "-", label=label))
    if candidates:
        handles += [Line2D([], [], color=COLOURS["candidate"], lw=1.0, alpha=0.55, label="other pair with a valid candidate"),
                    Line2D([], [], color=COLOURS["invalid"], lw=0.8, ls=":", label="pair with only invalid candidates")]
    ax.legend(handles=handles, loc="upper left", bbox_to_anchor=(1.0, 1.0), fontsize=8, frameon=False)
    if title:
        ax.set_title(_plain(title), fontsize=10, loc="left")
    return fig


def schema_graph_svg(name: str, root: str, parts: Sequence[str], tree: Sequence[GraphEdge], *,
                     extra: Sequence[GraphEdge] = (), candidates: Mapping[tuple[str, str], tuple[int, int]] | None = None,
                     title: str = "") -> Safe:
    """`schema_graph_figure` as an inline ``<svg>``."""
    return svg_of(schema_graph_figure(root, parts, tree, extra=extra, candidates=candidates, title=title), name)


# --- local models (Figs. 8 and 9) ----------------------------------------------------------------
@dataclass(frozen=True)
class LocalModelCurve:
    """A local model's translation prediction along one action, against the observations.

    ``x (k,)`` rad, ``mean (k, 3)`` m, ``sd (k, 3)`` m (of a new observation); ``x_train (n,)``/``y_train (n, 3)`` and
    ``x_test``/``y_test`` the observed relative translations (m) at the training and held-out steps.
    """

    title: str
    action: str
    x: np.ndarray
    mean: np.ndarray
    sd: np.ndarray
    x_train: np.ndarray
    y_train: np.ndarray
    x_test: np.ndarray
    y_test: np.ndarray
    held_fixed: str = ""


def local_model_svg(name: str, curve: LocalModelCurve, *, colour: str = "#1f77b4") -> Safe:
    fig = Figure(figsize=(11.0, 3.2), layout="constrained")
    axes = fig.subplots(1, 3)
    xd = np.degrees(curve.x)
    for k, (ax, comp) in enumerate(zip(axes, ("x", "y", "z"))):
        m = curve.mean[:, k] * 1e3
        s = 2 * curve.sd[:, k] * 1e3
        ax.fill_between(xd, m - s, m + s, color=colour, alpha=0.2, lw=0, label="±2 sd of a new observation")
        ax.plot(xd, m, color=colour, lw=1.8, label="prediction")
        ax.plot(np.degrees(curve.x_train), curve.y_train[:, k] * 1e3, "o", ms=3, color="#333", alpha=0.75,
                label="training observations")
        ax.plot(np.degrees(curve.x_test), curve.y_test[:, k] * 1e3, "o", ms=4, mfc="none", mec="#e6550d",
                label="held-out observations")
        ax.set_xlabel(_plain(f"{curve.action} (deg)"), fontsize=8.5)
        ax.set_ylabel(f"translation {comp} (mm)", fontsize=8.5)
        ax.tick_params(labelsize=7.5)
        ax.grid(alpha=0.3)
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="outside lower center", ncols=4, fontsize=7.5, frameon=False)
    fig.suptitle(_plain(curve.title), fontsize=9.5, x=0.01, ha="left")
    return svg_of(fig, name)


# --- over time (Figs. 16-21) -------------------------------------------------------------------
@dataclass(frozen=True)
class TimeMark:
    step: int
    kind: str  # "fault", "repair", "detected", "recovered"
    label: str = ""


@dataclass(frozen=True)
class Timeline:
    """Per-step series of a replay (lengths n): errors in m and rad (NaN where unseen)."""

    steps: np.ndarray
    end_effector_t: np.ndarray
    end_effector_r: np.ndarray
    tree_valid: np.ndarray
    learning: np.ndarray
    n_models: np.ndarray
    n_training: np.ndarray
    edge_windows: Mapping[str, np.ndarray] = field(default_factory=dict)  # window mean (m) of an edge label
    edge_windows_r: Mapping[str, np.ndarray] = field(default_factory=dict)  # window mean (rad) of an edge label
    theta_t: float = math.nan
    theta_r: float = math.nan
    end_effector: str = ""
    marks: Sequence[TimeMark] = ()


def _rolling_mean(values: np.ndarray, window: int) -> np.ndarray:
    """Mean of the finite values among the last `window` (NaN where none)."""
    finite = np.isfinite(values)
    v = np.where(finite, values, 0.0)
    csum = np.concatenate([[0.0], np.cumsum(v)])
    ccount = np.concatenate([[0], np.cumsum(finite)])
    idx = np.arange(len(values))
    lo = np.maximum(0, idx + 1 - window)
    count = ccount[idx + 1] - ccount[lo]
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(count > 0, (csum[idx + 1] - csum[lo]) / np.maximum(count, 1), np.nan)


def _spans(mask: np.ndarray, steps: np.ndarray) -> list[tuple[float, float]]:
    """Half-open step intervals where `mask` holds, as (start, stop)."""
    out = []
    start = None
    for k, m in enumerate(mask):
        if m and start is None:
            start = steps[k]
        elif not m and start is not None:
            out.append((float(start), float(steps[k])))
            start = None
    if start is not None:
        out.append((float(start), float(steps[-1] + 1)))
    return out


def timeline_svg(name: str, tl: Timeline, *, window: int = 15) -> Safe:
    """End-effector and edge errors over the steps with faults, detections and recoveries marked
    (Figs. 16, 18, 21), and the number of local models held (Figs. 17, 20)."""
    fig = Figure(figsize=(11.0, 7.2))
    ax_t, ax_r, ax_n = fig.subplots(3, 1, sharex=True, height_ratios=[2.2, 1.2, 1.2])
    s = tl.steps
    for ax in (ax_t, ax_r, ax_n):
        for a, b in _spans(tl.learning, s):
            ax.axvspan(a, b, color="#e8e8e8", lw=0, zorder=0)
        for a, b in _spans(~tl.tree_valid & ~tl.learning, s):
            ax.axvspan(a, b, color="#fbe3d6", lw=0, zorder=0)
        for m in tl.marks:
            if m.kind in ("fault", "repair"):
                ax.axvline(m.step, color=COLOURS[m.kind], lw=1.4, ls="-", zorder=1)
        ax.grid(alpha=0.3)
    ee = _plain(tl.end_effector or "end-effector")
    ax_t.plot(s, tl.end_effector_t * 1e3, color="#9ab", lw=0.7, label=f"{ee}: error at each step")
    ax_t.plot(s, _rolling_mean(tl.end_effector_t, window) * 1e3, color="#1f4e79", lw=1.8,
              label=f"{ee}: mean of the last {window} steps")
    palette = ["#d62728", "#9467bd", "#8c564b", "#e377c2", "#17becf"]
    for k, (label, values) in enumerate(tl.edge_windows.items()):
        ax_t.plot(s, values * 1e3, color=palette[k % len(palette)], lw=1.4, ls="--",
                  label=_plain(f"edge {label}: window mean"))
    if math.isfinite(tl.theta_t):
        ax_t.axhline(tl.theta_t * 1e3, color="#555", lw=1.0, ls=":", label=f"threshold {tl.theta_t * 1e3:.0f} mm")
    ax_t.set_ylabel("translation error (mm)", fontsize=9)
    ax_r.plot(s, np.degrees(tl.end_effector_r), color="#9ab", lw=0.7)
    rolling_r = np.degrees(_rolling_mean(tl.end_effector_r, window))
    ax_r.plot(s, rolling_r, color="#1f4e79", lw=1.8)
    for k, values in enumerate(tl.edge_windows_r.values()):
        ax_r.plot(s, np.degrees(values), color=palette[k % len(palette)], lw=1.4, ls="--")
    if math.isfinite(tl.theta_r):
        ax_r.axhline(math.degrees(tl.theta_r), color="#555", lw=1.0, ls=":")
    # an axis for the means and the threshold: single flipped observations (up to 180 deg) run off it
    drawn = [rolling_r, *(np.degrees(v) for v in tl.edge_windows_r.values())]
    ax_r.set_ylim(0, axis_top(np.concatenate(drawn) if drawn else rolling_r, math.degrees(tl.theta_r), math.nan))
    ax_r.set_ylabel("rotation error (deg)", fontsize=9)
    ax_n.step(s, tl.n_models, where="post", color="#333", lw=1.5, label="local models held")
    ax_n.step(s, tl.n_training, where="post", color="#e6550d", lw=1.2, label="of which still training")
    ax_n.set_ylabel("local models", fontsize=9)
    ax_n.set_xlabel("step", fontsize=9)
    top = ax_t.get_ylim()[1]
    for m in tl.marks:
        if m.kind == "detected":
            ax_t.plot([m.step], [top * 0.97], "v", ms=9, color=COLOURS["detected"], zorder=5)
            ax_t.annotate(_plain(m.label), (m.step, top * 0.97), xytext=(4, -12), textcoords="offset points",
                          fontsize=7.5, color=COLOURS["detected"])
        elif m.kind == "recovered":
            ax_t.plot([m.step], [top * 0.90], "o", ms=6, mfc="white", mec=COLOURS["recovered"], mew=1.6, zorder=5)
        elif m.kind in ("fault", "repair"):
            ax_n.annotate(_plain(m.label), (m.step, 0.02), xycoords=("data", "axes fraction"), xytext=(3, 3),
                          textcoords="offset points", fontsize=7.5, color=COLOURS[m.kind])
    ax_t.set_ylim(0, top)
    extra = [Line2D([], [], color=COLOURS["fault"], lw=1.4, label="fault (ground truth)"),
             Line2D([], [], color=COLOURS["repair"], lw=1.4, label="repair (ground truth)"),
             Line2D([], [], marker="v", ls="", color=COLOURS["detected"], label="detected"),
             Line2D([], [], marker="o", ls="", mfc="white", mec=COLOURS["recovered"], label="valid again")]
    handles, _ = ax_t.get_legend_handles_labels()
    kinds = {m.kind for m in tl.marks}
    extra = [h for h, k in zip(extra, ("fault", "repair", "detected", "recovered")) if k in kinds]
    ax_t.legend(handles=handles + extra, fontsize=7.5, loc="upper left", bbox_to_anchor=(1.0, 1.0), frameon=False)
    ax_n.legend(fontsize=7.5, loc="upper left", bbox_to_anchor=(1.0, 1.0), frameon=False)
    for ax in (ax_t, ax_r, ax_n):
        ax.tick_params(labelsize=8)
    fig.tight_layout()
    return svg_of(fig, name)


# --- why each detection was made ----------------------------------------------------------------
@dataclass(frozen=True)
class DetectionPanel:
    """The statistic of one failing edge around one detection, as the test judged it.

    ``steps (n,)``; ``statistic_t`` / ``statistic_r (n,)``: the window means (m, rad) or the CUSUM
    statistics (dimensionless) of the model that failed, NaN where it was not the edge's model (a switch:
    the CUSUMs of the remembered model's log-likelihood ratio against the edge, at the switch only);
    ``threshold_t`` / ``threshold_r``: the thresholds (same units); ``at``: the detection step and the
    two statistics then (what crossed)."""

    title: str
    test: str  # "window", "cusum" or "switch"
    steps: np.ndarray
    statistic_t: np.ndarray
    statistic_r: np.ndarray
    threshold_t: float
    threshold_r: float
    at: int
    at_t: float
    at_r: float
    #: a switch: its third CUSUM, of the two ratios summed, at the switch (NaN: none; same threshold)
    at_joint: float = math.nan

    def scaled(self) -> tuple[np.ndarray, np.ndarray, float, float, float, float, str, str]:
        """The series, thresholds and the detection's values in the units drawn (mm / deg for the window
        test), and the two axes' labels."""
        if self.test == "cusum":
            return (self.statistic_t, self.statistic_r, self.threshold_t, self.threshold_r, self.at_t, self.at_r,
                    "translation CUSUM", "rotation CUSUM")
        if self.test == "switch":
            return (self.statistic_t, self.statistic_r, self.threshold_t, self.threshold_r, self.at_t, self.at_r,
                    "translation switch CUSUM", "rotation switch CUSUM")
        return (self.statistic_t * 1e3, np.degrees(self.statistic_r), self.threshold_t * 1e3,
                math.degrees(self.threshold_r), self.at_t * 1e3, math.degrees(self.at_r),
                "translation window mean (mm)", "rotation window mean (deg)")


def axis_top(values: np.ndarray, threshold: float, at: float) -> float:
    """An axis top that shows the threshold, the detection's value and the series' bulk (its 98th
    percentile: a series with wild outliers does not squash the threshold onto the zero line)."""
    finite = values[np.isfinite(values)]
    bulk = float(np.percentile(finite, 98)) if finite.size else 0.0
    candidates = [x for x in (threshold, at, bulk) if math.isfinite(x)]
    return 1.15 * max(candidates) if candidates and max(candidates) > 0 else 1.0


def detections_svg(name: str, panels: Sequence[DetectionPanel]) -> Safe:
    """For each detection, the statistic that crossed (translation left, rotation right, and for a
    switch the CUSUM of the two ratios summed) with its threshold and the detection step marked."""
    joint = any(math.isfinite(p.at_joint) for p in panels)
    fig = Figure(figsize=(11.0 * (1.4 if joint else 1.0), 2.3 * max(len(panels), 1)))
    grid = fig.subplots(max(len(panels), 1), 3 if joint else 2, squeeze=False)
    for row, panel in zip(grid, panels):
        st, sr, lt, lr, at_t, at_r, label_t, label_r = panel.scaled()
        axes = [(row[0], st, lt, at_t, label_t), (row[1], sr, lr, at_r, label_r)]
        if joint and math.isfinite(panel.at_joint):
            axes.append((row[2], np.zeros_like(st), lt, panel.at_joint, "summed switch CUSUM"))
        elif joint:
            row[2].axis("off")
        for ax, values, limit, at, label in axes:
            ax.plot(panel.steps, values, color="#d62728", lw=1.4, label="statistic of the failing edge's model")
            ax.axhline(limit, color="#555", lw=1.0, ls="--", label=f"threshold {limit:.3g}")
            ax.axvline(panel.at, color=COLOURS["detected"], lw=1.0, ls=":")
            crossed = math.isfinite(at) and at >= limit
            ax.plot([panel.at], [at], "v" if crossed else "o", ms=8, color=COLOURS["detected"] if crossed else "#777",
                    zorder=5, label=f"at step {panel.at}: {at:.3g}" + (" (crossed)" if crossed else ""))
            ax.set_ylim(0, axis_top(values, limit, at))
            ax.set_ylabel(_plain(label), fontsize=8)
            ax.tick_params(labelsize=7.5)
            ax.grid(alpha=0.3)
            ax.legend(fontsize=7, loc="upper left", frameon=False)
        row[0].set_title(_plain(panel.title), fontsize=8.5, loc="left")
    for ax in grid[-1]:
        ax.set_xlabel("step", fontsize=8.5)
    fig.tight_layout()
    return svg_of(fig, name)


# --- benchmark curves (Fig. 15) ----------------------------------------------------------------
@dataclass(frozen=True)
class Curve:
    label: str
    x: np.ndarray
    y: np.ndarray
    x_label: str = ""
    y_label: str = ""


def curves_svg(name: str, curves: Sequence[Curve], *, title: str = "") -> Safe:
    """Curves grouped into one plot per pair of axis labels."""
    groups: dict[tuple[str, str], list[Curve]] = {}
    for c in curves:
        groups.setdefault((c.x_label, c.y_label), []).append(c)
    fig = Figure(figsize=(min(11.0, 5.4 * len(groups)), 3.6))
    axes = np.atleast_1d(fig.subplots(1, len(groups)))
    for ax, ((x_label, y_label), group) in zip(axes, groups.items()):
        for c in group:
            ax.plot(c.x, c.y, "o-", ms=3.5, lw=1.5, label=_plain(c.label))
        ax.set_xlabel(_plain(x_label), fontsize=9)
        ax.set_ylabel(_plain(y_label), fontsize=9)
        if len(group[0].x) and np.all(np.asarray(group[0].x) > 0) and np.ptp(np.log10(group[0].x)) > 1.2:
            ax.set_xscale("log")
        ax.grid(alpha=0.3)
        ax.tick_params(labelsize=8)
        ax.legend(fontsize=7.5)
    if title:
        fig.suptitle(_plain(title), fontsize=10, x=0.01, ha="left")
    fig.tight_layout()
    return svg_of(fig, name)
