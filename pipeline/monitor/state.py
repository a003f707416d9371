"""A monitor's whole state as a document and a dict of arrays (and back), so a robot's next log starts
from what the last one learned. Pure: `pipeline.io.state` writes them as ``monitor.json`` and
``monitor.npz`` (arrays, never pickle)."""
from __future__ import annotations

import math
from collections import deque
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import asdict

import numpy as np

from pipeline.errors import BodySchemaError
from pipeline.io import contracts as C
from pipeline.learn import gp
from pipeline.learn import kinematic as kin
from pipeline.learn.dataset import CAMERA
from pipeline.learn.schema import AnalyticModel, ModelKind
from pipeline.monitor.core import Monitor
from pipeline.monitor.events import Event
from pipeline.monitor.held import HeldModel
from pipeline.monitor.params import MonitorParams
from pipeline.monitor.repair import Repair
from pipeline.monitor.sequential import make_judge

FIT_ARRAYS = ("inputs", "mask", "target_mean", "weights", "length_scale", "noise_ratio", "amplitude",
              "noise_variance", "log_marginal_likelihood", "lml_grid")


def state_of(mon: Monitor) -> tuple[C.MonitorState, dict[str, np.ndarray]]:
    """The monitor's state: a document and its arrays (keys ``m<id>.<name>`` and ``buffer.*``)."""
    arrays: dict[str, np.ndarray] = {}
    models = []
    for m in mon._models.values():
        key = f"m{m.id}"
        if m.fit is not None:
            for name in FIT_ARRAYS:
                arrays[f"{key}.{name}"] = np.asarray(getattr(m.fit, name))
            arrays[f"{key}.grid_length_scales"] = np.array(m.fit.grid.length_scales)
            arrays[f"{key}.grid_noise_ratios"] = np.array(m.fit.grid.noise_ratios)
        learned = m.corrected.kinematic if m.corrected is not None else m.kinematic
        if learned is not None:
            arrays.update({f"{key}.kin.{k}": v for k, v in kin.to_arrays(learned).items()})
        if m.corrected is not None:
            g = m.corrected.correction
            for name in FIT_ARRAYS:
                arrays[f"{key}.cor.{name}"] = np.asarray(getattr(g, name))
            arrays[f"{key}.cor.grid_length_scales"] = np.array(g.grid.length_scales)
            arrays[f"{key}.cor.grid_noise_ratios"] = np.array(g.grid.noise_ratios)
        if m.prior is not None:
            arrays.update({f"{key}.prior.kin.{k}": v for k, v in kin.to_arrays(m.prior).items()})
        if m.analytic is not None:
            arrays[f"{key}.fixed"] = np.array(m.analytic.fixed)
            arrays[f"{key}.axes"] = np.array(m.analytic.axes).reshape(len(m.analytic.axes), 3)
            if m.analytic.joint_types:
                arrays[f"{key}.prismatic"] = np.array([t == "prismatic" for t in m.analytic.joint_types])
        if m.train_steps:
            arrays[f"{key}.train_steps"] = np.array(m.train_steps, dtype=np.int64)
            arrays[f"{key}.train_x"] = np.array(m.train_x).reshape(len(m.train_x), len(m.actions))
            arrays[f"{key}.train_y"] = np.array(m.train_y)
        models.append(C.HeldModelDoc(
            id=m.id, a=m.a, b=m.b, actions=list(m.actions), origin=m.origin, created_step=m.created_step,
            has_fit=m.fit is not None, has_analytic=m.analytic is not None, training=m.training,
            prior_valid=m.prior_valid, in_history=m.in_history, interval=m.interval,
            window=[(int(s), float(t), float(r)) for s, t, r in m.window],
            has_kinematic=m.kinematic is not None, has_corrected=m.corrected is not None,
            learns="kinematic" if m.learns is ModelKind.KINEMATIC else "gp",
            joint_kinds=list(m.joint_kinds), noise=(float(m.noise[0]), float(m.noise[1])),  # type: ignore[arg-type]
            anchor=m.anchor if m.prior is not None else None,  # type: ignore[arg-type]
            cusum=(float(m.cusum[0]), float(m.cusum[1])), alarm_step=m.alarm_step,
            whitened=[(float(t), float(r)) for t, r in m.whitened],
            noise_scale=(float(m.noise_scale[0]), float(m.noise_scale[1])),
            switch=(float(m.switch[0]), float(m.switch[1])), switch_joint=float(m.switch_joint),
            switch_against=m.switch_against,
            cusum_since=m.cusum_since, change_step=m.change_step))
    arrays.update(_step_arrays("buffer", mon._buffer))
    arrays.update(_step_arrays("recent", mon._recent))
    doc = C.MonitorState(
        params=asdict(mon.params), thresholds=None if mon.learning else mon.thresholds, parts=list(mon.parts),
        joints=list(mon.joints), end_effector=mon.end_effector,
        wanted_parts=None if mon._wanted_parts is None else list(mon._wanted_parts),
        learning=mon._learning, learn_at=mon._learn_at, buffer_parts=[list(o) for _, _, o in mon._buffer],
        last_step=mon._last_step, next_id=mon._next_id,
        joint_lo=[v if math.isfinite(v) else None for v in mon._joint_lo.tolist()],
        joint_hi=[v if math.isfinite(v) else None for v in mon._joint_hi.tolist()],
        models=models, tree=list(mon._tree), tree_ids=[(sorted(k), v) for k, v in mon._tree_ids.items()],
        repairs=[C.RepairDoc(failing=r.failing, a=r.a, b=r.b, queue=[list(s) for s in r.queue], position=r.position,
                             candidate=r.candidate, tried=r.tried) for r in mon._repairs.values()],
        events=[C.EventDoc.model_validate(e.to_dict()) for e in mon._log.events], open_event=mon._log.open,
        invalid_run=mon._invalid_run, invalid_since=mon._invalid_since, valid_since=mon._valid_since,
        joint_kinds=dict(mon._joint_kinds), noise=(float(mon._noise[0]), float(mon._noise[1])),  # type: ignore[arg-type]
        recent_parts=[list(o) for _, _, o in mon._recent])
    return doc, arrays


def _step_arrays(name: str, steps: Iterable[tuple[int, np.ndarray, Mapping[str, np.ndarray]]]) -> dict[str, np.ndarray]:
    """The arrays of kept steps ``(step, actions, observed poses)``: ``<name>.steps``, ``<name>.actions``
    and per step ``<name>.poses<k>`` (the document lists each step's parts)."""
    steps = list(steps)
    out: dict[str, np.ndarray] = {}
    if steps:
        out[f"{name}.steps"] = np.array([s for s, _, _ in steps], dtype=np.int64)
        out[f"{name}.actions"] = np.array([x for _, x, _ in steps])
    for k, (_, _, o) in enumerate(steps):
        if len(o) > 1:
            out[f"{name}.poses{k}"] = np.array([o[p] for p in o])
    return out


def _restored_steps(name: str, parts: Sequence[Sequence[str]], arrays: Mapping[str, np.ndarray]
                    ) -> list[tuple[int, np.ndarray, dict[str, np.ndarray]]]:
    """`_step_arrays`' steps again, from the arrays and each step's parts (the camera's pose is the identity)."""
    out = []
    for k, names in enumerate(parts):
        poses = arrays.get(f"{name}.poses{k}", np.zeros((0, 4, 4)))
        obs = {p: (np.eye(4) if p == CAMERA else poses[i]) for i, p in enumerate(names)}
        out.append((int(arrays[f"{name}.steps"][k]), arrays[f"{name}.actions"][k], obs))
    return out


def monitor_from_state(doc: C.MonitorState, arrays: Mapping[str, np.ndarray]) -> Monitor:
    """A monitor restored from `state_of`'s output, ready to take the next step. A state that does not
    hang together is a `BodySchemaError` naming what is wrong."""
    try:
        return _restore(doc, arrays)
    except (KeyError, TypeError, ValueError, IndexError, AssertionError) as exc:
        raise BodySchemaError(f"the monitor state is incomplete or inconsistent ({type(exc).__name__}: {exc})") from None


def _restore(doc: C.MonitorState, arrays: Mapping[str, np.ndarray]) -> Monitor:
    params = MonitorParams(**doc.params)
    mon = Monitor(params=params, parts=doc.wanted_parts, end_effector=doc.end_effector)
    mon.parts = tuple(doc.parts)
    if doc.thresholds is not None:
        mon._judge = make_judge(params, float(doc.thresholds[0]), float(doc.thresholds[1]))
    if doc.joints:
        mon._set_joints(doc.joints)
        mon._joint_lo = np.array([np.inf if v is None else v for v in doc.joint_lo], dtype=np.float64)
        mon._joint_hi = np.array([-np.inf if v is None else v for v in doc.joint_hi], dtype=np.float64)
    mon._learning, mon._learn_at = doc.learning, doc.learn_at
    mon._last_step, mon._next_id = doc.last_step, doc.next_id
    mon._buffer.extend(_restored_steps("buffer", doc.buffer_parts, arrays))
    mon._recent.extend(_restored_steps("recent", doc.recent_parts, arrays))
    for md in doc.models:
        key = f"m{md.id}"
        fit = None
        if md.has_fit:
            fit = _gp(arrays, f"{key}.")
        kinematic = corrected = None
        if md.has_kinematic or md.has_corrected:
            base = kin.from_arrays({k[len(key) + 5:]: v for k, v in arrays.items() if k.startswith(f"{key}.kin.")})
            if md.has_corrected:
                corrected = kin.CorrectedFit(base, _gp(arrays, f"{key}.cor."))
            else:
                kinematic = base
        analytic = None
        if md.has_analytic:
            prismatic = arrays.get(f"{key}.prismatic")
            types = () if prismatic is None else tuple("prismatic" if p else "revolute" for p in prismatic)
            analytic = AnalyticModel(tuple(arrays[f"{key}.fixed"]), tuple(arrays[f"{key}.axes"]), types)
        m = HeldModel(md.id, md.a, md.b, tuple(md.actions), md.origin, md.created_step,
                      np.array([mon._col[j] for j in md.actions], dtype=np.intp),
                      deque(((int(s), float(e_t), float(e_r)) for s, e_t, e_r in md.window), maxlen=params.d_test), fit=fit, analytic=analytic,
                      training=md.training, prior_valid=md.prior_valid, in_history=md.in_history,
                      interval=md.interval, kinematic=kinematic, corrected=corrected,
                      learns=ModelKind.KINEMATIC if md.learns == "kinematic" else ModelKind.GP,
                      joint_kinds=tuple(md.joint_kinds), noise=(float(md.noise[0]), float(md.noise[1])),
                      cusum=(float(md.cusum[0]), float(md.cusum[1])), alarm_step=md.alarm_step,
                      whitened=deque(((float(t), float(r)) for t, r in md.whitened), maxlen=params.d_test),
                      noise_scale=(float(md.noise_scale[0]), float(md.noise_scale[1])),
                      switch=(float(md.switch[0]), float(md.switch[1])), switch_joint=float(md.switch_joint),
                      switch_against=md.switch_against,
                      cusum_since=md.cusum_since, change_step=md.change_step)
        if md.anchor is not None:
            prefix = f"{key}.prior.kin."
            m.prior = kin.from_arrays({k[len(prefix):]: v for k, v in arrays.items() if k.startswith(prefix)})
            m.anchor = md.anchor
        if f"{key}.train_steps" in arrays:
            m.train_steps = [int(s) for s in arrays[f"{key}.train_steps"]]
            m.train_x = list(arrays[f"{key}.train_x"])
            m.train_y = list(arrays[f"{key}.train_y"])
        mon._models[m.id] = m
    mon._tree = [int(i) for i in doc.tree]
    for ids, tree_id in doc.tree_ids:
        mon._tree_ids[frozenset(int(i) for i in ids)] = int(tree_id)
    if not mon._learning:
        mon._tree_changed()
    for r in doc.repairs:
        mon._repairs[r.failing] = Repair(r.failing, r.a, r.b, [tuple(s) for s in r.queue], r.position, r.candidate,
                                         r.tried)
    mon._log.events = [Event.from_dict(e.model_dump()) for e in doc.events]
    mon._log.open = doc.open_event
    mon._invalid_run, mon._invalid_since, mon._valid_since = doc.invalid_run, doc.invalid_since, doc.valid_since
    mon._joint_kinds = dict(doc.joint_kinds)
    if doc.noise is not None:
        mon._noise = (float(doc.noise[0]), float(doc.noise[1]))
    return mon


def _gp(arrays: Mapping[str, np.ndarray], prefix: str) -> gp.BatchFit:
    grid = gp.GPGrid(tuple(arrays[f"{prefix}grid_length_scales"].tolist()),
                     tuple(arrays[f"{prefix}grid_noise_ratios"].tolist()))
    return gp.BatchFit(**{name: arrays[f"{prefix}{name}"] for name in FIT_ARRAYS}, grid=grid)
