"""The mutation fuzzer over small logs (see `tests.pipeline.io.fuzz`): a fixed, seeded corpus of
600 damaged copies of a 60-step and a 150-step fast-mode log and a 30-step rendered one, each
extracted in a forked child with a timeout and an address-space limit. (`make fuzz` runs 10,000 and
2,000 damaged bags for the results page; at 2,000 this test was a third of `make test`'s time.)"""
from __future__ import annotations

from pathlib import Path

import pytest

from tests.pipeline.io import fuzz as F

MUTANTS = 600


@pytest.fixture(scope="session")
def fuzz_logs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, bytes]:
    return F.make_logs(tmp_path_factory.mktemp("fuzz-logs"))


@pytest.mark.fuzz
@pytest.mark.slow
def test_no_mutant_gives_a_traceback_a_hang_a_blowup_or_a_silent_change(
        fuzz_logs: dict[str, bytes], tmp_path: Path) -> None:
    report = F.run_corpus(fuzz_logs, F.corpus_plan(MUTANTS, F.SHARES), seed=2026, workdir=tmp_path)
    figures = report.figures()
    print("fuzz figures:", figures)
    failures = report.failures()
    assert not failures, "\n".join(f"{o.kind} {o.log} mutant {o.index} ({o.ops}): {o.detail[-800:]}"
                                   for o in failures[:10])
    assert figures["mutants"] == MUTANTS
    # the corpus is not vacuous: it reaches every outcome that is not a failure
    assert figures["identical successes"] > 0 and figures["successes reporting damage"] > 0
    assert figures["clean errors"] > 0


@pytest.mark.fuzz
@pytest.mark.slow
def test_mutants_are_reproducible_and_change_the_file(fuzz_logs: dict[str, bytes]) -> None:
    data = fuzz_logs["fast60"]
    for index in range(40):
        ops, a, _ = F.mutant(data, 7, index)
        assert F.mutant(data, 7, index)[1] == a
        assert a != data, ops
    assert {F.mutant(data, 7, i)[0].split("+")[0] for i in range(200)} == set(F.MUTATIONS)
