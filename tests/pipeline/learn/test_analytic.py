from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from pipeline.cli.main import cli
from pipeline.io.schemas import load_schema
from pipeline.learn.schema import ModelKind
from recorder.arms import load_arm
from recorder.sim import Simulation
from tests.helpers import record_log


@pytest.mark.parametrize("arm_name", ["sturm4", "sturm7"])
def test_analytic_schema_is_the_urdf_kinematics(tmp_path: Path, arm_name: str) -> None:
    log = tmp_path / "x.mcap"
    record_log(log, arm=arm_name, steps=3, seed=1, teleport=True)
    res = CliRunner().invoke(cli, ["analytic", str(log), "-o", str(tmp_path / "an")])
    assert res.exit_code == 0, res.output
    schema = load_schema(tmp_path / "an")
    assert all(e.kind is ModelKind.ANALYTIC for e in schema.edges)
    with tempfile.TemporaryDirectory() as tmp:
        arm = load_arm(arm_name, fiducials=None, workdir=Path(tmp))
        sim = Simulation(arm, Path(tmp), render=False)
        try:
            rng = np.random.default_rng(0)
            for _ in range(5):
                q = {j: float(rng.uniform(*sim.limits[j])) for j in arm.commanded_joints}
                truth = dict(zip([f.part for f in arm.fiducials], sim.healthy_cam_from_parts(q, sim.camera)))
                pred = schema.predict(q)
                for part, pose in truth.items():
                    np.testing.assert_allclose(pred[part], pose, atol=1e-6, err_msg=part)  # PyBullet: float32
        finally:
            sim.close()


def test_analytic_needs_the_ground_truth_attachments(tmp_path: Path) -> None:
    from tests.helpers import strip_ground_truth

    log, stripped = tmp_path / "x.mcap", tmp_path / "s.mcap"
    record_log(log, arm="sturm2", steps=3, seed=1, teleport=True)
    strip_ground_truth(log, stripped)
    res = CliRunner().invoke(cli, ["analytic", str(stripped), "-o", str(tmp_path / "an")], standalone_mode=False)
    assert "an analytic schema needs the robot's URDF" in str(res.exception)
