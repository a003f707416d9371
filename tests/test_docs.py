"""The documentation: generated pages up to date, every relative link resolving, a short README, and
the API reference's signatures matching the code."""
from __future__ import annotations

import importlib
import importlib.util
import inspect
import re
from pathlib import Path
from types import ModuleType

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
PAGES = [ROOT / "README.md", *sorted(DOCS.rglob("*.md"))]


def load_script(path: Path) -> ModuleType:
    spec = importlib.util.spec_from_file_location(path.stem, path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_contracts_page_is_up_to_date() -> None:
    from pipeline.io.contracts import contracts_markdown

    assert (DOCS / "reference" / "contracts.md").read_text() == contracts_markdown(), \
        "docs/reference/contracts.md is out of date: run `make docs`"


def test_cli_reference_is_up_to_date() -> None:
    generator = load_script(DOCS / "make_cli_reference.py")
    assert (DOCS / "reference" / "cli.md").read_text() == generator.cli_reference(), \
        "docs/reference/cli.md is out of date: run `make docs`"


def test_cli_reference_lists_every_command_and_option() -> None:
    import click

    from pipeline.cli.main import cli as pipeline_cli
    from recorder.cli import cli as recorder_cli

    page = (DOCS / "reference" / "cli.md").read_text()
    for prog, group in (("pipeline", pipeline_cli), ("recorder", recorder_cli)):
        ctx = click.Context(group, info_name=prog)
        for name in group.list_commands(ctx):
            command = group.get_command(ctx, name)
            assert command is not None
            section = page.split(f"### `{prog} {name}`\n", 1)[1].split("\n### ", 1)[0]
            for param in command.params:
                if isinstance(param, click.Option) and not param.hidden:  # (hidden: an old name, deprecated)
                    assert any(f"`{opt}" in section or f" {opt}" in section for opt in param.opts), \
                        f"{prog} {name}: {param.opts[0]} missing from the reference"


def test_results_page_regenerates_from_the_result_files() -> None:
    generator = load_script(ROOT / "benchmarks" / "make_results_page.py")
    results = sorted((DOCS / "results").glob("*.json"))
    assert results, "docs/results/ holds no benchmark results"
    assert (DOCS / "results.md").read_text() == generator.results_page(DOCS / "results"), \
        "docs/results.md is out of date: run `make docs`"


def test_results_page_has_each_result_its_command_and_the_paper(tmp_path: Path) -> None:
    from pipeline.io.benchmarks import write_benchmark
    from pipeline.report.benchmarks import PAPER

    write_benchmark(tmp_path / "table1.json", name="table1", title="Table 1, short", script="benchmarks/table1_detect.py",
                    columns=["scenario", "after failure"], rows=[["joint | blocked", "16.6 +- 9.8"]],
                    notes=["a note"], argv=["--seeds", "2", "--json", "x.json"])
    write_benchmark(tmp_path / "other.json", name="other", title="Something else", script="benchmarks/other.py",
                    columns=["a"], rows=[[1.5]], argv=[])
    page = load_script(ROOT / "benchmarks" / "make_results_page.py").results_page(tmp_path)
    table1, other = page.split("## Table 1, short\n")[1], page.split("## Something else\n")[1].split("## ")[0]
    assert "`python benchmarks/table1_detect.py --seeds 2`" in table1  # the command, without where it wrote
    assert "| joint \\| blocked | 16.6 +- 9.8 |" in table1  # a pipe in a cell does not split it
    assert "- a note" in table1
    assert "**Short run**: `--seeds 2` instead of the protocol's 20" in table1
    assert PAPER["table1"].title in table1 and "16.50 ± 1.20" in table1
    assert "Short run" not in other and "Paper" not in other and "| 1.5 |" in other


def _without_code(text: str) -> str:
    text = re.sub(r"^```.*?^```", "", text, flags=re.S | re.M)
    text = re.sub(r"^(    |\t).*$", "", text, flags=re.M)  # indented code blocks
    return re.sub(r"`[^`\n]*`", "", text)


def _slug(heading: str) -> str:
    """GitHub's anchor of a heading."""
    text = heading.strip().lower().replace("`", "")
    return re.sub(r"[^\w\- ]", "", text).replace(" ", "-")


def _anchors(page: Path) -> set[str]:
    text = re.sub(r"^```.*?^```", "", page.read_text(), flags=re.S | re.M)
    return {_slug(m.group(1)) for m in re.finditer(r"^#{1,6} (.+)$", text, flags=re.M)}


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_relative_links_resolve(page: Path) -> None:
    text = _without_code(page.read_text())
    links = re.findall(r"\]\(([^)\s]+)\)", text)
    for target in links:
        if re.match(r"^[a-z]+:", target):
            continue  # http:, https:, mailto:
        path, _, anchor = target.partition("#")
        file = (page.parent / path).resolve() if path else page
        assert file.exists(), f"{page.relative_to(ROOT)} links to {target}, which does not exist"
        assert ROOT in file.parents or file == ROOT, f"{page.relative_to(ROOT)} links outside the project: {target}"
        if anchor and file.suffix == ".md":
            assert anchor in _anchors(file), f"{page.relative_to(ROOT)} links to {target}: no such heading"


def test_readme_is_short() -> None:
    lines = (ROOT / "README.md").read_text().count("\n")
    assert lines < 180, f"README.md has {lines} lines; keep it short and move the details into docs/"


def _resolve(dotted: str) -> object:
    parts = dotted.split(".")
    for k in range(len(parts), 0, -1):
        try:
            obj: object = importlib.import_module(".".join(parts[:k]))
        except ModuleNotFoundError:
            continue
        for attr in parts[k:]:
            obj = getattr(obj, attr)
        return obj
    raise AssertionError(f"cannot import {dotted}")


def _signature(obj: object, dotted: str) -> str:
    text = str(inspect.signature(obj))  # type: ignore[arg-type]
    if inspect.isclass(obj):
        text = text.removesuffix(" -> 'None'")
    elif "." in dotted and inspect.isclass(_resolve(dotted.rsplit(".", 1)[0])):
        text = re.sub(r"^\(self(, )?", "(", text)  # a method, documented without self
    return text.replace("'", "")


def test_api_reference_signatures_match_the_code() -> None:
    page = (DOCS / "reference" / "api.md").read_text()
    headings = re.findall(r"^#{2,4} `(pipeline(?:\.\w+)+)(\(.*\)(?: -> .+)?)`$", page, flags=re.M)
    assert len(headings) >= 15, "the API reference should document the public API by signature"
    for dotted, documented in headings:
        assert _signature(_resolve(dotted), dotted) == documented.replace("'", ""), \
            f"docs/reference/api.md: the signature of {dotted} differs from the code"
