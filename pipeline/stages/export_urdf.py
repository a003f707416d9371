"""Stage `export-urdf`: a body schema directory as a URDF file (`pipeline.learn.export`)."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from pipeline.errors import BodySchemaError, OutputError
from pipeline.io.files import write_text
from pipeline.io.schemas import load_schema
from pipeline.io.urdf import JointComment, write_urdf_text
from pipeline.learn.export import Approximation, robot_from_schema
from pipeline.learn.robot import RobotTree


@dataclass(frozen=True)
class ExportResult:
    robot: RobotTree
    approximations: list[Approximation]


def run_export_urdf(schema_dir: Path, output: Path, *, name: str | None = None, strict: bool = False,
                    force: bool = False) -> ExportResult:
    output = Path(output)
    if output.exists() and not force:
        raise OutputError(f"{output} exists; pass --force to overwrite it")
    if output.is_dir():
        raise OutputError(f"{output} is a directory; expected a .urdf file name")
    schema = load_schema(schema_dir)
    robot, approximations = robot_from_schema(schema, name=name or Path(schema_dir).resolve().name or "bodyschema")
    if strict and approximations:
        raise BodySchemaError(f"--strict: {approximations[0].describe()} (and {len(approximations) - 1} more)"
                              if len(approximations) > 1 else f"--strict: {approximations[0].describe()}")
    comments = [JointComment(f"{a.child}__fixed" if f"{a.child}__fixed" in robot.by_name
                             else f"{a.parent}__to__{a.child}", f"APPROXIMATED: {a.describe()}")
                for a in approximations]
    first = {a.child: next(j.name for j in robot.joints if j.child.startswith(f"{a.child}__") or j.child == a.child)
             for a in approximations}
    comments = [JointComment(first[a.child], c.text) for a, c in zip(approximations, comments)]
    header = (f"exported by pipeline export-urdf from the body schema {schema_dir}: the camera frame is the root link "
              f"{schema.root}, each body part a link; a joint's position is its command")
    write_text(output, write_urdf_text(robot, comments=comments, header=header))
    return ExportResult(robot, approximations)
