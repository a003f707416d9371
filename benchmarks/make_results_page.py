"""Write docs/results.md from the benchmark results in docs/results/*.json, never by hand.

    python benchmarks/make_results_page.py            # (re)write the page
    python benchmarks/make_results_page.py --check    # exit 1 if the page is out of date

Each result file is one `pipeline.io.contracts.BenchmarkResult`, written by a benchmark script with
``--json docs/results/NAME.json`` (`pipeline.io.benchmarks.write_benchmark`). The page has one
section per file: its title, the command that produced it, its table and notes, and the paper's
values beside it where the paper has them (`pipeline.report.benchmarks.PAPER`). A result measured
with fewer seeds or runs than the paper's protocol says so. `tests/test_docs.py` checks that the
committed page is what this script writes from the committed results.
"""
from __future__ import annotations

import shlex
import sys
from collections.abc import Sequence
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "docs" / "results"
PAGE = ROOT / "docs" / "results.md"

#: the size of the paper's protocol (and the scripts' defaults), per result name: option -> value
FULL_RUN: dict[str, dict[str, int]] = {
    "fig15": {"--seeds": 10},
    "table1": {"--seeds": 20, "--babble-seeds": 5},
    "table2": {"--runs": 20},
}

INTRO = """\
# Results

Written by `python benchmarks/make_results_page.py` (`make docs`) from the benchmark result files
in [`results/`](results/), never by hand. Each section gives the command that produced it; to
measure again, run that command with `--json docs/results/NAME.json`, then `make docs`. The file
format is `BenchmarkResult` in the [file contracts](reference/contracts.md); `pipeline report
--benchmarks DIR` shows the same files beside the paper in a run's report. What the figures mean,
and the figures of the scripts that do not write result files yet, are in the
[explanation](explanation.md).
"""


def _cell(value: object) -> str:
    if value is None:
        return ""
    if isinstance(value, float):
        text = f"{value:g}"
    else:
        text = str(value)
    text = " ".join(text.split()).replace("|", "\\|")
    pieces = text.split("`")
    return "`".join(p if k % 2 else p.replace("<", "&lt;").replace(">", "&gt;") for k, p in enumerate(pieces))


def _table(columns: Sequence[str], rows: Sequence[Sequence[object]]) -> list[str]:
    out = ["| " + " | ".join(_cell(c) for c in columns) + " |", "|" + "---|" * len(columns)]
    out += ["| " + " | ".join(_cell(v) for v in r) + " |" for r in rows]
    return out


def short_run(name: str, command: str) -> str | None:
    """Why a result is a short run (fewer seeds or runs than the paper's protocol), or None."""
    full = FULL_RUN.get(name.split("-")[0])
    if not full:
        return None
    try:
        args = shlex.split(command)
    except ValueError:
        return None
    given: dict[str, str] = {}
    for k, a in enumerate(args):
        if a.startswith("--") and "=" in a:
            key, _, value = a.partition("=")
            given[key] = value
        elif a.startswith("--") and k + 1 < len(args):
            given[a] = args[k + 1]
    short = []
    for option, value in full.items():
        try:
            used = int(given.get(option, value))
        except ValueError:
            continue
        if used < value:
            short.append(f"`{option} {used}` instead of the protocol's {value}")
    return ", ".join(short) if short else None


def _paper_key(name: str) -> str | None:
    from pipeline.report.benchmarks import PAPER

    for key in (name, name.split("-")[0]):
        if key in PAPER:
            return key
    return None


def results_page(directory: Path = RESULTS) -> str:
    """The page, as Markdown, from every ``*.json`` result in `directory`."""
    from pipeline.io.benchmarks import read_benchmarks
    from pipeline.report.benchmarks import PAPER

    # the paper's experiments first, in the paper's order, then the others by file name
    order = {name: k for k, name in enumerate(FULL_RUN)}
    results = sorted(read_benchmarks(Path(directory)),
                     key=lambda r: (order.get(_paper_key(r[1].name) or "", len(order)), r[0].name))
    out = [INTRO.rstrip("\n"), ""]
    if results:
        out += ["| result | command | file |", "|---|---|---|"]
        for path, doc in results:
            out.append(f"| {_cell(doc.title)} | `{_cell(doc.command)}` | "
                       f"[`results/{path.name}`](results/{path.name}) |")
        out.append("")
    else:
        out += ["No results yet.", ""]
    for path, doc in results:
        out += [f"## {_cell(doc.title)}", "",
                f"Measured with `{doc.command}` (file [`results/{path.name}`](results/{path.name})).", ""]
        short = short_run(doc.name, doc.command)
        if short:
            out += [f"**Short run**: {short}; the spread of a short run is wide, so compare its means "
                    "with the paper's loosely.", ""]
        if doc.columns and doc.rows:
            out += _table(doc.columns, doc.rows) + [""]
        if doc.notes:
            out += [f"- {_cell(n)}" for n in doc.notes] + [""]
        if doc.curves:
            labels = ", ".join(dict.fromkeys(c.label for c in doc.curves))
            out += [f"Curves in the result file (drawn in `report.html`): {_cell(labels)}.", ""]
        key = _paper_key(doc.name)
        if key is not None:
            paper = PAPER[key]
            out += [f"**{_cell(paper.title)}**", ""] + _table(paper.columns, paper.rows) + [""]
            if paper.notes:
                out += [f"- {_cell(n)}" for n in paper.notes] + [""]
    return "\n".join(out).rstrip("\n") + "\n"


def main(argv: list[str]) -> int:
    text = results_page()
    if "--check" in argv:
        if not PAGE.exists() or PAGE.read_text() != text:
            print(f"{PAGE.name} is out of date: run `python benchmarks/make_results_page.py`", file=sys.stderr)
            return 1
        return 0
    PAGE.write_text(text)
    print(f"wrote {PAGE.relative_to(ROOT)} from {len(list(RESULTS.glob('*.json')))} result(s)", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
