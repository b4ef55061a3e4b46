"""The URDF loads in an independent URDF library (yourdfpy), is driven by the JointState
names, and its forward kinematics with the contract's angles reproduces the segments'
orientations relative to the pelvis."""
import os

import numpy as np
import pytest
import yourdfpy
from scipy.spatial.transform import Rotation

from marcha_common import contract
from marcha_description.model import SegmentLengths, kinematic_chain, segment_orientations
from marcha_description.urdf import robot_description

SHIPPED = os.path.join(os.path.dirname(__file__), "..", "urdf", "marcha_lower_body.urdf")


def _load(tmp_path, lengths=None):
    path = tmp_path / "model.urdf"
    path.write_text(robot_description(lengths))
    return yourdfpy.URDF.load(str(path), load_meshes=False)


def _synthetic_session(n, seed):
    """Segment orientations in world built from known angles through the contract's own
    joint rotation (knee and ankle flex only, as the model), pelvis anywhere."""
    rng = np.random.default_rng(seed)
    pelvis = Rotation.random(n, random_state=seed)
    orient = {"pelvis": pelvis}
    for side in contract.SIDES:
        hip = np.column_stack([rng.uniform(-0.6, 1.2, n), rng.uniform(-0.4, 0.4, n), rng.uniform(-0.5, 0.5, n)])
        knee = np.column_stack([rng.uniform(-0.1, 1.4, n), np.zeros(n), np.zeros(n)])
        ankle = np.column_stack([rng.uniform(-0.5, 0.4, n), np.zeros(n), np.zeros(n)])
        thigh = pelvis * contract.angles_to_joint_rotation("hip", side, hip)
        shank = thigh * contract.angles_to_joint_rotation("knee", side, knee)
        orient[f"thigh_{side}"], orient[f"shank_{side}"] = thigh, shank
        orient[f"foot_{side}"] = shank * contract.angles_to_joint_rotation("ankle", side, ankle)
    return orient


def test_the_shipped_urdf_is_the_generated_one():
    with open(SHIPPED, encoding="utf-8") as f:
        assert f.read() == robot_description(), \
            "regenerate: ros2 run marcha_description urdf -o urdf/marcha_lower_body.urdf"


def test_the_urdf_loads_and_its_joints_are_the_joint_state_names(tmp_path):
    robot = _load(tmp_path)
    assert robot.validate()
    assert tuple(robot.actuated_joint_names) == contract.JOINT_NAMES
    assert all(robot.joint_map[n].type == "revolute" for n in contract.JOINT_NAMES)
    assert robot.base_link == "pelvis"
    assert set(contract.SEGMENTS) <= set(robot.link_map)


def test_urdf_forward_kinematics_reproduces_the_segment_orientations(tmp_path):
    robot = _load(tmp_path)
    orient = _synthetic_session(40, seed=7)
    # The recorded angles: the contract's decomposition, as the joint-angle node computes them.
    angles = contract.joint_angles_from_orientations(orient)
    worst = 0.0
    for k in range(40):
        robot.update_cfg({n: float(angles[n][k]) for n in contract.JOINT_NAMES})
        for seg in contract.SEGMENTS[1:]:
            rel = orient["pelvis"][k].inv() * orient[seg][k]
            fk = Rotation.from_matrix(robot.get_transform(seg, "pelvis")[:3, :3])
            worst = max(worst, (rel.inv() * fk).magnitude())
    assert worst < 1e-6


def test_urdf_and_model_agree_on_positions_and_lengths(tmp_path):
    lengths = SegmentLengths(hip_width=0.21, thigh=0.47, shank=0.44, ankle_height=0.07, foot_length=0.27)
    robot = _load(tmp_path, lengths)
    chain = kinematic_chain(lengths)
    rng = np.random.default_rng(3)
    cfg = {n: float(v) for n, v in zip(contract.JOINT_NAMES, rng.uniform(-1, 1, len(contract.JOINT_NAMES)))}
    robot.update_cfg(cfg)
    ours = segment_orientations(chain, cfg)
    for seg in contract.SEGMENTS[1:]:
        fk = Rotation.from_matrix(robot.get_transform(seg, "pelvis")[:3, :3])
        assert (ours[seg].inv() * fk).magnitude() < 1e-9
    for side, sign in (("r", -1.0), ("l", 1.0)):
        hip = robot.get_transform(f"thigh_{side}", "pelvis")[:3, 3]
        knee = robot.get_transform(f"shank_{side}", "pelvis")[:3, 3]
        ankle = robot.get_transform(f"foot_{side}", "pelvis")[:3, 3]
        np.testing.assert_allclose(hip, [0.0, sign * 0.105, 0.0], atol=1e-12)
        assert np.linalg.norm(knee - hip) == pytest.approx(0.47)
        assert np.linalg.norm(ankle - knee) == pytest.approx(0.44)


def test_urdf_command_writes_a_subject_model(tmp_path):
    from marcha_common.cli_testing import command, run
    out = tmp_path / "s.urdf"
    res = run(command("marcha_description", "urdf", "--height", "1.9", "--thigh", "0.5", "-o", out))
    assert res.returncode == 0, res.stderr
    robot = yourdfpy.URDF.load(str(out), load_meshes=False)
    assert robot.joint_map["knee_flexion_r"].origin[2, 3] == pytest.approx(-0.5)
    assert robot.joint_map["ankle_dorsiflexion_r"].origin[2, 3] == pytest.approx(-0.246 * 1.9)


def test_the_skeletons_closed_form_quaternions_are_the_models_rotations():
    from marcha_description.model import joint_rotations
    from marcha_description.skeleton import Skeleton
    sk = Skeleton()
    angles = np.random.default_rng(5).uniform(-3, 3, (200, len(contract.JOINT_NAMES)))
    angles[7, 3] = np.nan
    fast = sk.joint_quaternions(contract.JOINT_NAMES, angles)
    reference = joint_rotations(sk.chain, {n: angles[:, i] for i, n in enumerate(contract.JOINT_NAMES)})
    for n in contract.JOINT_NAMES:
        ok = np.isfinite(angles[:, contract.JOINT_NAMES.index(n)])
        assert (Rotation.from_quat(fast[n][ok]).inv() * reference[n][ok]).magnitude().max() < 1e-12
    assert np.isnan(fast["knee_flexion_r"][7]).all()
    frames = sk.joint_transforms(5, contract.JOINT_NAMES, angles[7])
    assert "shank_r" not in {f.child for f in frames} and len(frames) == len(contract.JOINT_NAMES) - 1
