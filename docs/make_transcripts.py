"""Run the command transcripts of README.md and docs/tutorial.md and write their real output back.

A transcript is an indented block whose lines start with ``$ `` (a command) followed by its output.
Every command of a page runs in order in one scratch directory (the venv's ``bin`` first on
``PATH``, as the pages say), and its output (stderr and stdout, as a terminal shows them) replaces
the page's. A page may leave lines out, and marks each omission: a line ``...`` stands for any
number of lines, a line ending in `` ...`` for the rest of that line; the regenerated page keeps
those marks where they were (each shown line is placed by its words, numbers aside). Figures that
differ from run to run (``in 1.2 s``, ``212 steps/s``, a report's kB) are not compared.

    python docs/make_transcripts.py            # run every page's commands, rewrite the pages
    python docs/make_transcripts.py --check    # run them, exit 1 with a diff where a page is stale

The README runs first; a command the tutorial shares with it is not run twice (its files are
already there). `tests/test_transcripts.py` runs ``--check`` (about four minutes: the recording is
rendered).
"""
from __future__ import annotations

import argparse
import difflib
import os
import re
import subprocess
import sys
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PAGES = (ROOT / "README.md", ROOT / "docs" / "tutorial.md")
INDENT = "    "
ELLIPSIS = "..."
#: figures that differ from run to run, masked before pages and outputs are compared
VOLATILE = [(re.compile(r"\bin \d+(?:\.\d+)? s\b"), "in <s> s"),
            (re.compile(r"\b\d+ steps/s\b"), "<n> steps/s"),
            (re.compile(r"\(\d+ kB\)"), "(<n> kB)")]


class TranscriptError(Exception):
    """A command failed, or a page's shown line has no place in the real output."""


@dataclass
class Block:
    """One transcript: its commands, each with the page's output lines (indent removed)."""

    start: int  # index of the block's first line in the page
    end: int  # one past its last line
    commands: list[tuple[str, list[str]]] = field(default_factory=list)


def blocks(lines: list[str]) -> list[Block]:
    """The transcripts of a page's lines."""
    out: list[Block] = []
    i = 0
    while i < len(lines):
        if not lines[i].startswith(INDENT + "$ "):
            i += 1
            continue
        block = Block(i, i)
        while i < len(lines) and lines[i].startswith(INDENT) and lines[i].strip():
            text = lines[i][len(INDENT):]
            if text.startswith("$ "):
                block.commands.append((text[2:], []))
            else:
                block.commands[-1][1].append(text)
            i += 1
        block.end = i
        out.append(block)
    return out


def masked(line: str) -> str:
    for pattern, repl in VOLATILE:
        line = pattern.sub(repl, line)
    return line


def _key(line: str) -> str:
    """A line's words with every number as ``#`` (how a shown line is placed in new output)."""
    return re.sub(r"-?\d+(?:\.\d+)?(?:e-?\d+)?", "#", masked(line)).rstrip()


def _is_gap(line: str) -> bool:
    return line.strip() == ELLIPSIS


def _is_prefix(line: str) -> bool:
    return line.rstrip().endswith(" " + ELLIPSIS)


def _cut_like(actual: str, shown: str) -> str:
    """`actual` cut after as many words as `shown` has before its `` ...``."""
    words = shown.rstrip()[:-len(ELLIPSIS)].rstrip().split(" ")
    lead = len(actual) - len(actual.lstrip(" "))
    cut = actual.lstrip(" ").split(" ")[:len([w for w in words if w])]
    return " " * lead + " ".join(cut) + " " + ELLIPSIS


def regenerate(shown: list[str], actual: list[str]) -> list[str]:
    """The page's output lines for a command whose real output is `actual`: all of it where the page
    shows all, else the same lines and omissions as `shown`, with the real text."""
    if not any(_is_gap(s) or _is_prefix(s) for s in shown):
        return list(actual)
    out: list[str] = []
    i = 0
    for s in shown:
        if _is_gap(s):
            if not out or not _is_gap(out[-1]):
                out.append(s)
            continue
        want = _key(s[:-len(ELLIPSIS)].rstrip() if _is_prefix(s) else s)
        j = next((j for j in range(i, len(actual))
                  if (_key(actual[j]).startswith(want) if _is_prefix(s) else _key(actual[j]) == want)), None)
        if j is None:  # its words changed: the next line with the same first three words
            head = " ".join(want.split()[:3])
            j = next((j for j in range(i, len(actual)) if _key(actual[j]).startswith(
                " " * (len(s) - len(s.lstrip())) + head)), None)
        if j is None:
            raise TranscriptError(f"the shown line {s.strip()[:80]!r} is not in the output; edit the page")
        if j > i and not (out and _is_gap(out[-1])):
            out.append(" " * (len(actual[j]) - len(actual[j].lstrip())) + ELLIPSIS)
        out.append(_cut_like(actual[j], s) if _is_prefix(s) else actual[j])
        i = j + 1
    if i < len(actual) and not (out and _is_gap(out[-1])):
        out.append(" " * (len(actual[i]) - len(actual[i].lstrip())) + ELLIPSIS)
    return out


def run_command(command: str, work: Path) -> list[str]:
    """`command` in `work` with the venv's bin first on PATH; its output lines (stderr with stdout)."""
    env = dict(os.environ)
    env["PATH"] = f"{Path(sys.executable).parent}{os.pathsep}{env.get('PATH', '')}"
    env["PYTHONUNBUFFERED"] = "1"
    env["XDG_CACHE_HOME"] = str(work / ".cache")
    env.pop("COLUMNS", None)
    res = subprocess.run(["bash", "-c", command], cwd=work, env=env, stdout=subprocess.PIPE,
                         stderr=subprocess.STDOUT, text=True)
    if res.returncode != 0:
        raise TranscriptError(f"`{command}` exited {res.returncode}: {res.stdout.strip()[-300:]}")
    return res.stdout.rstrip("\n").split("\n") if res.stdout.strip() else []


def transcribe(page: Path, work: Path, done: dict[str, list[str]]) -> str:
    """The page with every transcript's output from a real run in `work` (`done`: the commands run
    already, and their output)."""
    lines = page.read_text().split("\n")
    out: list[str] = []
    at = 0
    for block in blocks(lines):
        out += lines[at:block.start]
        for command, shown in block.commands:
            if command not in done:
                print(f"{page.name}: $ {command}", file=sys.stderr)
                done[command] = run_command(command, work)
            out.append(INDENT + "$ " + command)
            out += [INDENT + line for line in regenerate(shown, done[command])]
        at = block.end
    out += lines[at:]
    return "\n".join(out)


def _same(a: str, b: str) -> bool:
    return [masked(x) for x in a.split("\n")] == [masked(x) for x in b.split("\n")]


def run(work: Path, *, check: bool, reuse: bool = False) -> list[str]:
    """Transcribe every page in `work`; rewrite the stale ones (or, with `check`, return their diffs).
    `reuse`: take the outputs a previous run in `work` kept (for editing a page's shown lines)."""
    import json

    kept = work / ".outputs.json"
    done: dict[str, list[str]] = json.loads(kept.read_text()) if reuse and kept.is_file() else {}
    diffs = []
    for page in PAGES:
        old = page.read_text()
        try:
            new = transcribe(page, work, done)
        finally:
            kept.write_text(json.dumps(done, indent=1))
        if _same(old, new):
            continue
        if check:
            diffs.append("".join(difflib.unified_diff(old.splitlines(True), new.splitlines(True),
                                                      str(page.relative_to(ROOT)), "a real run")))
        else:
            page.write_text(new)
            print(f"wrote {page.relative_to(ROOT)}", file=sys.stderr)
    return diffs


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--check", action="store_true", help="Change no page; exit 1 with a diff where one is stale.")
    ap.add_argument("--work", type=Path, default=None, help="Run the commands here (default: a temporary directory).")
    ap.add_argument("--reuse", action="store_true",
                    help="With --work: reuse the outputs of the commands an earlier run there made.")
    args = ap.parse_args()
    if args.reuse and args.work is None:
        raise SystemExit("make_transcripts: --reuse needs --work (the directory of the earlier run)")
    try:
        if args.work is not None:
            args.work.mkdir(parents=True, exist_ok=True)
            diffs = run(args.work, check=args.check, reuse=args.reuse)
        else:
            with tempfile.TemporaryDirectory() as tmp:
                diffs = run(Path(tmp), check=args.check)
    except TranscriptError as exc:
        raise SystemExit(f"make_transcripts: {exc}") from None
    for d in diffs:
        print(d)
    if diffs:
        raise SystemExit(f"make_transcripts: {len(diffs)} page(s) differ from a real run; "
                         "`python docs/make_transcripts.py` rewrites them")


if __name__ == "__main__":
    main()
