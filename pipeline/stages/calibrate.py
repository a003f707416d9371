"""Stage `calibrate`: a nominal URDF refined against measurements (`pipeline.learn.calibrate`).

Input: an extraction directory (`pipeline extract`, `pipeline import-measurements`) or a
measurements YAML (industrial_calibration's form, read by `pipeline.io.importers`). Output, in one
directory: ``schema.json`` (analytic edges, like `pipeline analytic`'s: `load_schema`, `pipeline
control` and `pipeline detect --initial` read it), ``calibration.json`` (`contracts.CalibrationDoc`)
and ``calibrated.urdf`` (the nominal file with the refined origins, plus a ``camera_optical`` link
and a link per part, each hung by a fixed joint).
"""
from __future__ import annotations

import hashlib
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.errors import ConfigError, InputFileError
from pipeline.io import contracts as C
from pipeline.io.extracted import read_extracted
from pipeline.io.files import check_run_directory, file_digest, replaced_directory, write_document, write_text
from pipeline.io.importers import import_measurements
from pipeline.io.schemas import SCHEMA_FILE
from pipeline.io.urdf import ExtraLink, read_urdf, replace_origins
from pipeline.learn import calibrate as K
from pipeline.learn.dataset import Dataset, dataset_from_tables, first_steps
from pipeline.learn.robot import RobotTree
from pipeline.learn.schema import BodySchema
from pipeline.transforms import CAMERA_FRAME, invert, pose_from_matrix

CALIBRATED_URDF = "calibrated.urdf"
FILES = (SCHEMA_FILE, C.CalibrationDoc.FILE, CALIBRATED_URDF)


@dataclass(frozen=True)
class CalibrateResult:
    doc: C.CalibrationDoc
    schema: C.SchemaDoc
    calibration: K.Calibration


def _pose(m: np.ndarray) -> C.PoseDoc:
    t, q = pose_from_matrix(m)
    return C.PoseDoc(t=tuple(float(v) for v in t), q=tuple(float(v) for v in q))  # type: ignore[arg-type]


def _errors(s: K.PoseErrorStats) -> C.PoseErrorsDoc:
    def value(v: float) -> float | None:
        return None if math.isnan(v) else v

    return C.PoseErrorsDoc(n=s.n, translation_median=value(s.translation_median),
                           translation_p95=value(s.translation_p95), rotation_median=value(s.rotation_median),
                           rotation_p95=value(s.rotation_p95))


def load_measurements(path: Path, tree: RobotTree, *, part: str, joint_names: Sequence[str] | None) -> Dataset:
    """An extraction directory or a measurements YAML as a `Dataset`; a YAML's joint values are, by
    default, the URDF's first movable joints (parents first)."""
    path = Path(path)
    if path.is_dir():
        if joint_names:
            raise ConfigError("--joint-names is for a measurements YAML; an extraction names its joints")
        return read_extracted(path)[0]
    if not path.exists():
        raise InputFileError(f"{path}: no such file or directory; expected a measurements YAML or an extraction")
    if joint_names is None:
        probe = import_measurements(path, part=part)
        n = len(probe.summary.joints)
        movable = tree.movable_joints
        if n > len(movable):
            raise InputFileError(f"{path} gives {n} joint values per measurement; {tree.name} has {len(movable)} "
                                 "movable joints")
        joint_names = list(movable[:n])
    result = import_measurements(path, part=part, joint_names=list(joint_names))
    return dataset_from_tables(result.observations, result.actions, source=str(path))


def part_links(tree: RobotTree, ds_parts: Sequence[str], given: Sequence[tuple[str, str]]) -> dict[str, str]:
    """part -> link from ``--part LINK=PART`` (checked against the URDF and the data); without any,
    a part named like a link is on it, and a single part on a robot with a single leaf link is on that."""
    out: dict[str, str] = {}
    for link, part in given:
        if link not in tree.links:
            raise ConfigError(f"--part {link}={part}: the URDF ({tree.name}) has no link {link!r} (links: "
                              f"{', '.join(tree.links)})")
        if part not in ds_parts:
            raise ConfigError(f"--part {link}={part}: no observations of part {part!r} (the data has: "
                              f"{', '.join(ds_parts)})")
        if part in out:
            raise ConfigError(f"--part: part {part} is placed twice")
        out[part] = link
    if out:
        return out
    out = {p: p for p in ds_parts if p in tree.links}
    if not out and len(ds_parts) == 1 and len(tree.leaves) == 1:
        out = {ds_parts[0]: tree.leaves[0]}
    if not out:
        raise ConfigError(f"say which link carries each observed part: --part LINK=PART (parts: {', '.join(ds_parts)}; "
                          f"leaf links of {tree.name}: {', '.join(tree.leaves)})")
    return out


def _digest(*paths: Path) -> str:
    h = hashlib.sha256()
    for p in paths:
        h.update(file_digest(p).encode())
    return h.hexdigest()


def run_calibrate(source: Path, urdf: Path, out_dir: Path, *, parts: Sequence[tuple[str, str]] = (),
                  joint_names: Sequence[str] | None = None, params: K.CalibrationParams | None = None,
                  folds: int = 5, force: bool = False, learn_steps: int | None = None) -> CalibrateResult:
    """Calibrate `urdf` against the measurements of `source` (an extraction or a measurements YAML),
    from its first `learn_steps` steps only if given (a log whose later steps hold a fault)."""
    params = params or K.CalibrationParams()
    tree, urdf_text = read_urdf(urdf)
    yaml_part = parts[0][1] if len(parts) == 1 else "target"
    ds = load_measurements(source, tree, part=yaml_part, joint_names=joint_names)
    if learn_steps is not None:
        ds = first_steps(ds, learn_steps)
    placement = part_links(tree, ds.parts[1:], parts)
    digest = _digest(Path(source), Path(urdf))
    check_run_directory(Path(out_dir), own=FILES, document=C.CalibrationDoc.FILE, cls=C.CalibrationDoc,
                        input_sha256=digest, force=force, what="a calibration")
    cal = K.calibrate(tree, ds, placement, params=params)
    heldout = None
    if folds:
        h = K.heldout_errors(tree, ds, placement, folds=folds, params=params, noise=(cal.sigma_t, cal.sigma_r))
        heldout = C.HeldOutDoc(folds=h.folds, nominal=_errors(h.nominal), calibrated=_errors(h.calibrated),
                               per_part={p: (_errors(a), _errors(b)) for p, (a, b) in h.per_part.items()})
    commanded = [j for j in ds.joints if j in tree.by_name and tree.joint(j).type.movable]
    schema = K.schema_document(cal, commanded, _ranges(tree, ds, commanded))
    end_effector = BodySchema.from_document(schema).end_effector  # check it builds
    provenance = C.Provenance(stage="calibrate", input=str(source), input_sha256=digest,
                              params={"urdf": str(urdf), "parts": placement, "loss": params.loss.value,
                                      "f_scale": params.f_scale, "sigma_t": params.sigma_t,
                                      "sigma_r": params.sigma_r, "prior_t": params.prior_t,
                                      "prior_r": params.prior_r, "folds": folds, "learn_steps": learn_steps})
    schema = schema.model_copy(update={"end_effector": end_effector, "provenance": provenance})
    corrections = []
    for j in cal.joints:
        nominal, calibrated = tree.joint(j).origin, cal.tree.joint(j).origin
        d = invert(nominal) @ calibrated
        from scipy.spatial.transform import Rotation

        rot = np.degrees(Rotation.from_matrix(d[:3, :3]).as_rotvec())
        corrections.append(C.JointCorrectionDoc(joint=j, nominal_origin=_pose(nominal),
                                                calibrated_origin=_pose(calibrated),
                                                translation_mm=tuple(float(v) for v in d[:3, 3] * 1e3),  # type: ignore[arg-type]
                                                rotation_deg=tuple(float(v) for v in rot)))  # type: ignore[arg-type]
    doc = C.CalibrationDoc(
        provenance=provenance, robot=tree.name, urdf=str(urdf), urdf_sha256=file_digest(Path(urdf)), parts=placement,
        joints=list(cal.joints), held_at_zero=list(cal.held), loss=params.loss.value, f_scale=params.f_scale, sigma_t_m=cal.sigma_t,
        sigma_r_rad=cal.sigma_r, noise_estimated=cal.noise_estimated, prior_t_m=params.prior_t,
        prior_r_rad=params.prior_r, n_observations=cal.n_observations, n_parameters=cal.n_parameters,
        evaluations=cal.evaluations, converged=cal.converged, fit=_errors(cal.fit_errors), heldout=heldout,
        cam_from_root=_pose(cal.cam_from_root), link_from_part={p: _pose(m) for p, m in cal.link_from_part.items()},
        corrections=corrections)
    with replaced_directory(Path(out_dir)) as out:  # the set replaces the old whole (a killed run leaves the old)
        write_text(out / CALIBRATED_URDF, calibrated_urdf(urdf_text, cal))
        write_document(out / SCHEMA_FILE, schema)
        write_document(out / C.CalibrationDoc.FILE, doc)
    return CalibrateResult(doc, schema, cal)


def _ranges(tree: RobotTree, ds: Dataset, joints: Sequence[str]) -> dict[str, tuple[float, float]]:
    """Each joint's URDF limits, or (continuous joints, none given) the range it was measured over."""
    out = {}
    for j in joints:
        limits = tree.joint(j).limits
        col = ds.actions[:, ds.joints.index(j)]
        out[j] = limits if limits is not None else (float(col.min()), float(col.max()))
    return out


def calibrated_urdf(nominal_text: str, cal: K.Calibration) -> str:
    extra = [ExtraLink(CAMERA_FRAME, cal.tree.root, invert(cal.cam_from_root),
                       "calibrated camera (OpenCV optical frame: z forward, y down)")]
    extra += [ExtraLink(part, link, cal.link_from_part[part], f"calibrated placement of part {part}")
              for part, link in cal.part_links.items() if part not in cal.tree.links]
    origins: Mapping[str, np.ndarray] = {j: cal.tree.joint(j).origin for j in cal.joints}
    return replace_origins(nominal_text, origins, extra=extra,
                           comment=f"calibrated by pipeline calibrate: the origins of {', '.join(cal.joints)} refined")
