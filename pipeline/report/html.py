"""HTML building blocks of the report: escaping, tables, sections and the page.

Every string that comes from a run or a log (part, joint, topic and arm names, scenario, file
names) is inserted through `esc`; markup built here is a `Safe` string and is inserted as is. A
table cell, a paragraph or a section body that is a plain `str` is always escaped, so a name such as
``<script>`` can only ever appear as text.
"""
from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from html import escape


class Safe(str):
    """Markup built by this module (its inputs already escaped); inserted without escaping."""


def esc(value: object) -> Safe:
    """`value` as HTML text (a `Safe` value is returned unchanged)."""
    if isinstance(value, Safe):
        return value
    return Safe(escape(str(value), quote=True))


def join(parts: Iterable[object], sep: str = "") -> Safe:
    return Safe(esc(sep).join(esc(p) for p in parts))


def tag(name: str, *children: object, **attrs: object) -> Safe:
    """``<name attrs>children</name>``; attribute names ending in ``_`` lose it (``class_``)."""
    attr = "".join(f' {k.rstrip("_").replace("_", "-")}="{esc(v)}"' for k, v in attrs.items() if v is not None)
    return Safe(f"<{name}{attr}>{join(children)}</{name}>")


def p(*children: object, **attrs: object) -> Safe:
    return tag("p", *children, **attrs)


def code(text: object) -> Safe:
    return tag("code", text)


def table(columns: Sequence[object], rows: Iterable[Sequence[object]], *, class_: str | None = None,
          caption: object | None = None) -> Safe:
    head = tag("tr", *(tag("th", c) for c in columns))
    body = join(tag("tr", *(tag("td", c) for c in row)) for row in rows)
    cap = tag("caption", caption) if caption is not None else ""
    return tag("table", cap, tag("thead", head), tag("tbody", body), class_=class_)


def definition_table(rows: Iterable[tuple[object, object]]) -> Safe:
    return tag("table", tag("tbody", join(tag("tr", tag("th", k), tag("td", v)) for k, v in rows)), class_="facts")


def section(anchor: str, title: object, *body: object) -> Safe:
    return tag("section", tag("h2", title), *body, id=anchor)


def figure(svg_or_img: Safe, caption: object, *, scroll: bool = False) -> Safe:
    """A figure and its caption; with `scroll`, shown at its own size in a frame that scrolls across
    (a figure too wide for the page, whose text would shrink below legible)."""
    if scroll:
        return tag("figure", tag("div", svg_or_img, class_="scroll"), tag("figcaption", caption))
    return tag("figure", svg_or_img, tag("figcaption", caption))


def bar(fraction: float) -> Safe:
    """A horizontal bar for a fraction in [0, 1] (pure CSS)."""
    width = 0.0 if not math.isfinite(fraction) else max(0.0, min(1.0, fraction)) * 100
    return Safe(f'<span class="bar"><span style="width:{width:.1f}%"></span></span>')


def image_png(data_base64: str, alt: object, *, width: int, height: int) -> Safe:
    return Safe(f'<img src="data:image/png;base64,{data_base64}" alt="{esc(alt)}" width="{width}" '
                f'height="{height}">')


# --- numbers -----------------------------------------------------------------------------------
def number(value: float | None, digits: int = 1, unit: str = "") -> str:
    if value is None or not math.isfinite(value):
        return "n/a"
    return f"{value:.{digits}f}{(' ' + unit) if unit else ''}"


def mm(metres: float | None, digits: int = 1) -> str:
    return number(None if metres is None else metres * 1e3, digits, "mm")


def deg(radians: float | None, digits: int = 1) -> str:
    return number(None if radians is None else math.degrees(radians), digits, "deg")


def percent(fraction: float | None, digits: int = 1) -> str:
    return number(None if fraction is None else fraction * 100, digits, "%")


def step(value: int | None) -> str:
    return "not yet" if value is None else str(int(value))


# --- the page ----------------------------------------------------------------------------------
CSS = """
body { font-family: 'DejaVu Sans', Verdana, sans-serif; font-size: 15px; line-height: 1.45; color: #222;
       max-width: 1150px; margin: 0 auto; padding: 1em 1.5em 3em; background: #fff; }
h1 { font-size: 1.6em; margin-bottom: 0.2em; }
h2 { font-size: 1.3em; border-bottom: 2px solid #ddd; padding-bottom: 0.15em; margin-top: 1.8em; }
h3 { font-size: 1.08em; margin-bottom: 0.3em; }
.subtitle { color: #555; margin-top: 0; }
.verdict { font-size: 1.12em; padding: 0.7em 1em; border-radius: 6px; border-left: 6px solid; }
.verdict.ok { background: #e9f6ec; border-color: #2ca02c; }
.verdict.alert { background: #fdf0e6; border-color: #e6550d; }
.verdict.warn { background: #fff8dc; border-color: #d4a017; }
table { border-collapse: collapse; margin: 0.6em 0 1em; font-size: 0.92em; }
th, td { border: 1px solid #ccc; padding: 0.25em 0.55em; text-align: left; vertical-align: top; }
thead th { background: #f2f2f2; }
table.facts th { background: #f7f7f7; font-weight: normal; color: #444; white-space: nowrap; }
caption { caption-side: top; text-align: left; font-weight: bold; padding-bottom: 0.3em; }
.bar { display: inline-block; width: 120px; height: 0.8em; background: #eee; border: 1px solid #bbb;
       vertical-align: middle; margin-right: 0.4em; }
.bar span { display: block; height: 100%; background: #4c78a8; }
figure { margin: 0.8em 0 1.4em; }
figure svg { max-width: 100%; height: auto; }
figure .scroll { overflow-x: auto; }
figure .scroll svg { max-width: none; }
figcaption { color: #444; font-size: 0.9em; margin-top: 0.3em; max-width: 60em; }
.frames { display: flex; flex-wrap: wrap; gap: 12px; }
.frames figure { margin: 0; width: 540px; }
.frames img { width: 540px; height: auto; border: 1px solid #ccc; }
.side { display: flex; flex-wrap: wrap; gap: 1.5em; align-items: flex-start; }
.note { color: #555; font-size: 0.92em; }
code { background: #f4f4f4; padding: 0 0.25em; border-radius: 3px; font-size: 0.92em; }
nav { font-size: 0.92em; margin: 0.5em 0 1em; }
nav a { margin-right: 1em; }
footer { margin-top: 3em; color: #666; font-size: 0.85em; border-top: 1px solid #ddd; padding-top: 0.5em; }
"""


def page(title: object, *body: object) -> str:
    """The whole document: one file, no scripts, no external resources."""
    return ("<!DOCTYPE html>\n" + tag(
        "html",
        tag("head", Safe('<meta charset="utf-8">'),
            Safe('<meta name="viewport" content="width=device-width, initial-scale=1">'),
            Safe("<meta http-equiv=\"Content-Security-Policy\" content=\"default-src 'none'; "
                 "img-src data:; style-src 'unsafe-inline'\">"),
            tag("title", title), tag("style", Safe(CSS))),
        tag("body", *body), lang="en") + "\n")
