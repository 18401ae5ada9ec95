"""One URDF geometry reader (``mjca.robot.geometry_meshes``) for the self-filter and the glTF
models: a sphere is the same mesh in both."""

from __future__ import annotations

import io

import numpy as np
import trimesh

import mjca
from mjca.io.robot_models import GLTF_FROM_LINK, robot_models

URDF = """<?xml version="1.0"?>
<robot name="stick">
  <link name="base"><collision><geometry><box size="0.2 0.2 0.1"/></geometry></collision></link>
  <link name="arm">
    <inertial><mass value="1.0"/><inertia ixx="0.01" iyy="0.01" izz="0.01" ixy="0" ixz="0" iyz="0"/></inertial>
    <collision><origin xyz="0 0 0.3"/><geometry><sphere radius="0.07"/></geometry></collision>
  </link>
  <link name="tip"/>
  <joint name="j1" type="revolute"><parent link="base"/><child link="arm"/><axis xyz="0 0 1"/>
    <limit lower="-3" upper="3" velocity="2" effort="10"/></joint>
  <joint name="fix" type="fixed"><parent link="arm"/><child link="tip"/><origin xyz="0 0 0.6"/></joint>
</robot>
"""

TOML = """
name = "stick"
arm_joints = ["j1"]
[urdf]
path = "stick.urdf"
[skeleton]
frames = ["arm", "tip"]
radii = [0.05]
[envelopes]
mesh_links = ["arm"]
"""


def test_a_sphere_is_one_mesh_for_the_self_filter_and_the_model(tmp_path):
    (tmp_path / "stick.urdf").write_text(URDF)
    (tmp_path / "stick.toml").write_text(TOML)
    robot = mjca.Robot.load(tmp_path / "stick.toml")
    (envelope,) = robot.collision_meshes["arm"]  # in the link frame, origin applied
    model = robot_models(robot, "collision")["arm"]
    scene = trimesh.load(io.BytesIO(model.data), file_type="glb")
    (drawn,) = scene.dump() if isinstance(scene, trimesh.Scene) else [scene]
    p_link = trimesh.transform_points(drawn.vertices, np.linalg.inv(GLTF_FROM_LINK))
    assert len(envelope.vertices) == len(p_link) == len(trimesh.creation.icosphere(subdivisions=3).vertices)
    np.testing.assert_allclose(np.sort(p_link, axis=0), np.sort(envelope.vertices, axis=0), atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(envelope.vertices - [0, 0, 0.3], axis=1), 0.07, atol=1e-9)
