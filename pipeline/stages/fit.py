"""Stage `fit`: an extraction in, every candidate local model out (`pipeline.learn.candidates`)."""
from __future__ import annotations

import hashlib
import json
import time
from dataclasses import asdict
from pathlib import Path

from pipeline.errors import InputFileError
from pipeline.io import contracts as C
from pipeline.io.extracted import read_extracted
from pipeline.io.files import check_run_directory, replaced_directory, write_document
from pipeline.io.schemas import CANDIDATES_FILE, FILES, FIT_FILE, MODELS_DIR, set_digests, write_candidates
from pipeline.learn.candidates import FitParams, fit_candidates
from pipeline.learn.dataset import first_steps, joint_ranges


def extraction_digest(summary: C.ExtractSummary) -> str | None:
    """One sha256 for an extraction's set of tables (from the digests its summary records)."""
    if not summary.tables:
        return None
    return hashlib.sha256(json.dumps(summary.tables, sort_keys=True).encode()).hexdigest()


def run_fit(extract_dir: Path, out_dir: Path, params: FitParams, *, force: bool = False) -> C.FitInfo:
    """Fit every candidate of an extraction into `out_dir`; returns ``fit.json``'s document."""
    d = Path(extract_dir)
    out = Path(out_dir)
    ds, summary = read_extracted(d)
    digest = extraction_digest(summary)
    check_run_directory(out, own=FILES, document=FIT_FILE, cls=C.FitInfo, input_sha256=digest, force=force,
                        what="fitted candidates")
    if params.learn_steps is not None:
        ds = first_steps(ds, params.learn_steps)
    if len(ds.steps) < 2 * params.test_every:
        raise InputFileError(f"{d}: {len(ds.steps)} steps are too few to fit; need at least {2 * params.test_every} "
                             f"(with test_every={params.test_every}) and many more for a useful model")
    never = [p for p in ds.parts if not ds.seen[ds.part_index(p)].any()]
    if never:
        raise InputFileError(f"{d}: body part {never[0]} is never observed")
    t0 = time.perf_counter()
    cs = fit_candidates(ds, params)
    seconds = time.perf_counter() - t0
    if cs.rare_parts:
        part, n = next(iter(cs.rare_parts.items()))
        raise InputFileError(f"{d}: body part {part} is seen in only {n} training steps; a local model needs at least "
                             f"{params.min_samples} (min_samples): record longer or remove the part")
    assert cs.sigma_estimate is not None
    info = C.FitInfo(
        provenance=C.Provenance(stage="fit", input=str(d), input_sha256=digest, params=asdict(params),
                                upstream=[summary.provenance]),
        parts=list(ds.parts), joints=list(ds.joints), joint_ranges=joint_ranges(ds),
        theta_t_m=cs.theta_t, theta_r_rad=cs.theta_r, theta_source="auto" if params.theta_auto else "params",
        noise_estimate=C.NoiseEstimate.model_validate(cs.sigma_estimate), n_steps=len(ds.steps), n_train=cs.n_train,
        n_test=cs.n_test, n_candidates=len(cs.rows), n_valid=int(sum(r["valid"] for r in cs.rows)),
        fit_seconds=seconds, position_only=list(cs.position_only),
        diagnostics=C.FitDiagnostics(joints_not_excited=list(cs.not_excited),
                                     needs_more_actions={p: list(a) for p, a in cs.needs_more_actions.items()},
                                     visibility={p: float(ds.seen[i].mean()) for i, p in enumerate(ds.parts)}))
    # one set replaces the old as a whole (a killed run leaves the old set): the old models and the
    # schema chosen among them go, they are derived from the old candidates
    with replaced_directory(out) as tmp:
        write_candidates(tmp, cs)
        names = [CANDIDATES_FILE, *sorted(str(p.relative_to(tmp)) for p in (tmp / MODELS_DIR).rglob("*.npz"))]
        files = set_digests(tmp, names)  # read back only as one set
        write_document(tmp / FIT_FILE, info.model_copy(update={"fit_seconds": None, "files": files}))  # no timings
    return info
