"""Markers as parts: a rendered log without its fiducial layout; the markers that move rigidly together
are learned as bundles, one part per link, and the structure puts exactly the right joints between them."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from pipeline.io.schemas import load_schema
from pipeline.transforms import CAMERA_FRAME, matrix_from_pose
from recorder.babble import ObserveMode
from tests.helpers import load, record_log, run_main
from tests.userlogs import (
    REALSENSE_IMAGE,
    REALSENSE_INFO,
    ROBOT_COMMAND,
    TAG_TOPIC,
    repack_as_realsense_bag,
    write_tag_array_bag,
)


def joint_mismatches(edges: list[tuple[str, str, tuple[str, ...]]], link_of: dict[str, int],
                     joints: tuple[str, ...]) -> list[str]:
    """The tree edges whose actions are not exactly the joints between their parts' links (a serial
    arm: link k follows joint k - 1; the camera is on link 0 with the base)."""
    out = []
    for parent, child, actions in edges:
        a, b = sorted((link_of[parent], link_of[child]))
        if set(actions) != set(joints[a:b]):
            out.append(f"{parent}-{child}: {sorted(actions)}, expected {sorted(joints[a:b])}")
    return out


@pytest.mark.sim
@pytest.mark.slow
def test_marker_bundles_become_parts_and_the_structure_is_exact(tmp_path: Path, arm_workdir: Path) -> None:
    full = tmp_path / "full.mcap"
    record_log(full, arm="sturm6", steps=120, seed=2, observe=ObserveMode.CAMERA, teleport=True)
    # what a user with tags stuck on a real arm records: a ROS 2 bag of a RealSense driver's topics and
    # the commands, no layout, no ground truth
    log = tmp_path / "bag"
    repack_as_realsense_bag(full, log)
    topics = ["--image-topic", REALSENSE_IMAGE, "--camera-info-topic", REALSENSE_INFO, "--command-topic", ROBOT_COMMAND]
    model = load("sturm6", arm_workdir)
    joints = model.commanded_joints
    assert len(model.fiducials) == len(joints) + 1  # one marker cube per link, base first
    # the researcher knows the marker sizes: 90 mm, the last three cubes' 75 mm, and names one marker
    names = tmp_path / "names.yaml"
    small = [i for f in model.fiducials if f.marker_size != 0.09 for i in f.ids]
    names.write_text("".join(f"{i}: {{size: 0.075}}\n" for i in small) + "3: base_side\n")
    link_of_marker = {f"marker_{i}": k for k, f in enumerate(model.fiducials) for i in f.ids}

    # without a layout the log cannot be read as before: one line that says what to pass
    out = run_main(["extract", str(log), "-o", str(tmp_path / "no"), *topics])
    assert out.exit_code == 1 and "no fiducials.json attachment" in out.output and "--marker-size" in out.output

    ex = tmp_path / "ex"
    out = run_main(["extract", str(log), "-o", str(ex), "--marker-size", "0.09", "--marker-names", str(names),
                    *topics, "--json"])
    assert out.exit_code == 0, out.output
    summary = json.loads(out.stdout)
    parts = summary["parts"]
    assert summary["source"] == "images" and "learned" in out.stderr and "marker bundle(s)" in out.stderr
    # every part is markers of one link; the base's bundle carries the name given to marker 3
    members = {p: summary["bundles"][p]["markers"] if p in summary["bundles"] else
               ["marker_3" if p == "base_side" else p] for p in parts}
    assert "base_side" in parts and "marker_3" in members["base_side"] and len(members["base_side"]) >= 2
    link_of = {p: {link_of_marker[m] for m in ms} for p, ms in members.items()}
    assert all(len(links) == 1 for links in link_of.values()), link_of
    link_of = {p: links.pop() for p, links in link_of.items()} | {CAMERA_FRAME: 0}
    assert len(set(link_of.values())) == len(model.fiducials)  # every link is seen
    # bundled, a link is seen far more often than through any one marker
    alone = tmp_path / "alone"
    out = run_main(["extract", str(log), "-o", str(alone), "--marker-size", "0.09", "--marker-names", str(names),
                    *topics, "--no-bundles", "--min-visibility", "0", "--json"])
    assert out.exit_code == 0, out.output
    single = json.loads(out.stdout)
    assert len(single["parts"]) >= 20 and single["bundles"] == {} and len(parts) < len(single["parts"]) - 10
    best_alone = {k: max(r for p, r in single["detection_rate"].items() if link_of_marker.get(p, 0) == k)
                  for k in range(1, len(model.fiducials))}
    best_bundled = {k: max(r for p, r in summary["detection_rate"].items() if link_of[p] == k)
                    for k in range(1, len(model.fiducials))}
    assert sum(best_bundled.values()) > 1.5 * sum(best_alone.values()), (best_bundled, best_alone)
    # the learned layout is a fiducials.json: extracting with it gives the same parts and poses
    layout = json.loads((ex / "layout.json").read_text())
    assert {p["name"] for p in layout["parts"]} >= set(parts)
    again = tmp_path / "again"
    out = run_main(["extract", str(log), "-o", str(again), "--layout", str(ex / "layout.json"), *topics, "--json"])
    assert out.exit_code == 0, out.output
    assert set(json.loads(out.stdout)["parts"]) >= set(parts)
    a = pd.read_parquet(ex / "observations.parquet")
    b = pd.read_parquet(again / "observations.parquet")
    merged = a.merge(b, on=["step", "part"])
    assert len(merged) == len(a) and np.allclose(merged.tx_x, merged.tx_y)

    # the same markers as a tag detector's output (apriltag_ros): the same bundles, from poses alone
    obs = pd.read_parquet(alone / "observations.parquet")
    actions = pd.read_parquet(alone / "actions.parquet")
    tags: dict[int, dict[int, np.ndarray]] = {}
    for row in obs.itertuples():
        marker = 3 if row.part == "base_side" else int(str(row.part).removeprefix("marker_"))
        tags.setdefault(int(row.t_ns), {})[marker] = matrix_from_pose([row.tx, row.ty, row.tz],
                                                                      [row.qx, row.qy, row.qz, row.qw])
    commands = [(int(r.t_ns), list(joints), [getattr(r, j) for j in joints]) for r in actions.itertuples()]
    write_tag_array_bag(tmp_path / "tags", commands, tags, size=0.09)
    out = run_main(["extract", str(tmp_path / "tags"), "-o", str(tmp_path / "tag_ex"), "--command-topic",
                    ROBOT_COMMAND, "--observed-topic", TAG_TOPIC, "--json"])
    assert out.exit_code == 0, out.output
    tagged = json.loads(out.stdout)
    for part, bundle in tagged["bundles"].items():
        assert len({link_of_marker[f"marker_{m.removeprefix('tag_')}"] for m in bundle["markers"]}) == 1, part
    assert len(tagged["bundles"]) >= len(summary["bundles"]) - 1

    m = tmp_path / "m"
    # the structure needs one joint per edge: layer 1 (complexity 2 finds the same at three times the cost)
    out = run_main(["fit", str(ex), "-o", str(m), "--theta", "auto", "--max-complexity", "1"])
    assert out.exit_code == 0, out.output
    out = run_main(["select", str(m), "--json"])
    assert out.exit_code == 0, out.output
    doc = json.loads(out.stdout)
    assert doc["layer"] == 1 and len(doc["edges"]) == len(parts)
    edges = [(e["parent"], e["child"], tuple(e["actions"])) for e in doc["edges"]]
    assert joint_mismatches(edges, link_of, joints) == []
    # every part's path to the camera carries exactly the joints of its link
    schema = load_schema(m)
    assert all(schema.actions_to_root(p) == set(joints[:link_of[p]]) for p in parts)
    # the check can fail: the same tree judged against a wrong assignment of parts to links
    shifted = {p: (k + 1) % len(model.fiducials) if k == 3 else k for p, k in link_of.items()}
    assert joint_mismatches(edges, shifted, joints)


def write_apriltag_log(path: Path, n: int = 6) -> None:
    """A log of drawn AprilTag 36h11 frames: tag 5 still, tag 12 turning with the command, tag 40 in one frame."""
    import cv2

    from pipeline.io import contracts as C
    from pipeline.io import logs as L
    from pipeline.transforms import matrix_from_rotvec
    from tests.pipeline.perception.test_markers import H, K, W, marker_pose, render

    with L.LogWriter(path) as w:
        for k in range(n):
            t = (k + 1) * 10**9
            q = 0.3 * k
            w.write(C.TOPIC_COMMAND, C.TYPE_JOINT_STATE, {"header": L.header(t), "name": ["j"], "position": [q],
                                                          "velocity": [], "effort": []}, t)
            p = np.zeros((3, 4))
            p[:, :3] = K
            w.write(C.TOPIC_CAMERA_INFO, C.TYPE_CAMERA_INFO, {
                "header": L.header(t, CAMERA_FRAME), "height": H, "width": W, "distortion_model": "plumb_bob",
                "d": [0.0] * 5, "k": K.flatten().tolist(), "r": np.eye(3).flatten().tolist(), "p": p.flatten().tolist(),
                "binning_x": 0, "binning_y": 0,
                "roi": {"x_offset": 0, "y_offset": 0, "height": 0, "width": 0, "do_rectify": False}}, t)
            turning = marker_pose(0.7, 0.0, offset=(0.1, 0.0)) @ matrix_from_rotvec(np.array([0.0, 0.0, q]))
            faces = [(5, 0.08, marker_pose(0.75, 15.0, offset=(-0.12, 0.02))), (12, 0.08, turning)]
            if k == 2:
                faces.append((40, 0.08, marker_pose(0.8, 5.0, offset=(0.0, -0.12))))
            ok, png = cv2.imencode(".png", render(faces, dictionary="DICT_APRILTAG_36h11"))
            w.write(C.TOPIC_IMAGE, C.TYPE_COMPRESSED_IMAGE, {"header": L.header(t, CAMERA_FRAME), "format": "png",
                                                             "data": png.tobytes()}, t)


def test_apriltags_in_images_and_the_options_errors(tmp_path: Path) -> None:
    log = tmp_path / "tags.mcap"
    write_apriltag_log(log)
    names = tmp_path / "names.yaml"
    names.write_text("5: base_tag\n12: {name: arm_tag}\n")
    out = run_main(["extract", str(log), "-o", str(tmp_path / "ex"), "--marker-size", "0.08", "--dictionary",
                    "tag36h11", "--marker-names", str(names), "--json"])
    assert out.exit_code == 0, out.output
    summary = json.loads(out.stdout)
    assert summary["parts"] == ["base_tag", "arm_tag"] and summary["detection_rate"] == {"base_tag": 1.0, "arm_tag": 1.0}
    assert summary["parts_left_out"] == {"marker_40": pytest.approx(1 / 6)}
    assert "left out 1 part(s) seen in fewer than 20% of the steps: marker_40 (17%)" in out.stderr
    obs = pd.read_parquet(tmp_path / "ex" / "observations.parquet")
    arm = obs[obs.part == "arm_tag"]
    assert np.allclose(arm[["tx", "ty", "tz"]].to_numpy(), [0.1, 0.0, 0.7], atol=0.003)  # turning in place
    # the ArUco default dictionary finds none of them: one line that says so
    out = run_main(["extract", str(log), "-o", str(tmp_path / "x"), "--marker-size", "0.08"])
    assert out.exit_code == 1 and "no marker was ever seen" in out.output and out.output.count("\n") == 1

    def fails(args: list[str], code: int, match: str) -> None:
        result = run_main(["extract", str(log), "-o", str(tmp_path / "y"), *args])
        assert result.exit_code == code and match in result.output, result.output
        assert "Traceback" not in result.output
        if code == 1:
            assert result.output.startswith("pipeline: error: ") and result.output.count("\n") == 1

    fails(["--marker-size", "nan"], 2, "'nan' is not finite")
    fails(["--marker-size", "-0.1"], 2, "must be > 0")
    fails(["--marker-size", "0.08", "--layout", str(names)], 2, "do not give --layout as well")
    fails(["--marker-names", str(names)], 2, "give --marker-size as well")
    fails(["--marker-size", "0.08", "--min-visibility", "1.5"], 2, "--min-visibility")
    fails(["--marker-size", "0.08", "--dictionary", "tag99"], 1, "--dictionary 'tag99' is not an OpenCV marker")
    fails(["--marker-size", "0.08", "--marker-names", str(tmp_path / "none.yaml")], 1, "no such marker names file")
    bad = tmp_path / "bad.yaml"
    bad.write_text("5: [unclosed\n")
    fails(["--marker-size", "0.08", "--marker-names", str(bad)], 1, "is not valid YAML")
    bad.write_text("5: {name: a, size: .nan}\n")
    fails(["--marker-size", "0.08", "--marker-names", str(bad)], 1, "size must be a positive number of metres")
