"""Hostile parameter files: an alias bomb, a number of millions of digits, a recursive alias, an
over-long value, integers beyond 64 bits and non-finite floats: each is one line naming the file
(exit 1), read in bounded time and memory, with a bounded excerpt of the value."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import pytest

from pipeline.errors import ConfigError
from pipeline.io.params import stage_params
from tests.helpers import run_main

BOMB = "a: &a [x, x, x, x, x, x, x, x, x]\n" + "".join(
    f"{chr(98 + k)}: &{chr(98 + k)} [{', '.join(['*' + chr(97 + k)] * 9)}]\n" for k in range(9)) + "fit: {}\n"

HOSTILE = {
    "alias bomb": (BOMB, "expands to more than"),
    "huge integer": ("fit:\n  min_samples: " + "9" * 5_001 + "\n", "a number of 5001 characters"),  # > int()'s 4,300
    "5,000,001 digits": ("fit:\n  min_samples: " + "9" * 5_000_001 + "\n", "larger than 1 MB"),
    "recursive alias": ("fit: &f\n  min_samples: *f\n", "refers to the node that holds it"),
    "long string": ("fit:\n  robust: '" + "y" * 100_001 + "'\n", "a value of 100001 characters"),
    "64-bit overflow": ("fit:\n  min_samples: 123456789012345678901234567890\n", "out of range"),
    "not finite": ("fit:\n  theta_t: .nan\n", "finite"),
    "not YAML": ("fit: [1, 2\n", "not valid YAML (line"),
}


@pytest.mark.parametrize("kind", sorted(HOSTILE))
def test_a_hostile_params_file_is_one_line(tmp_path: Path, kind: str) -> None:
    text, expected = HOSTILE[kind]
    params = tmp_path / "params.yaml"
    params.write_text(text)
    r = run_main(["fit", str(tmp_path / "nowhere"), "-o", str(tmp_path / "out"), "--params", str(params)])
    assert r.exit_code == 1, r.output
    assert "Traceback" not in r.output and len(r.output.strip().splitlines()) == 1, r.output[:500]
    assert str(params) in r.output and expected in r.output, r.output[:500]
    assert len(r.output) < 600  # a bounded excerpt, never the value


@dataclass(frozen=True)
class _Block:
    n: int = 3
    x: float = 1.0


@pytest.mark.parametrize("kind", ["alias bomb", "huge integer", "recursive alias"])
def test_the_library_reader_has_the_same_limits(tmp_path: Path, kind: str) -> None:
    params = tmp_path / "params.yaml"
    params.write_text(HOSTILE[kind][0].replace("fit", "block"))
    with pytest.raises(ConfigError, match="refused as a parameter file"):
        stage_params(_Block, "block", params)


def test_range_checked_numbers_in_a_block(tmp_path: Path) -> None:
    params = tmp_path / "params.yaml"
    params.write_text("block:\n  n: 99999999999999999999999\n")
    with pytest.raises(ConfigError, match=r"block\.n: the integer .* is out of range"):
        stage_params(_Block, "block", params)
    params.write_text("block:\n  x: .inf\n")
    with pytest.raises(ConfigError, match=r"block\.x: inf is not finite"):
        stage_params(_Block, "block", params)
    params.write_text("block:\n  n: 5\n  x: 2.5\n")
    assert stage_params(_Block, "block", params) == _Block(5, 2.5)
