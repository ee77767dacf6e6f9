"""The MuJoCo scene of the HRI disassembly task (docs/simulation.md): a base with its slot, the
peg held by a compliant task-space controller, the two place targets and the worker's body for
the viewer.

Frame: robot base at the origin on the table top (z = 0), x forward, y to the robot's left,
z up, metres. The peg's centre sits on the slot's axis; its top centre is the TCP.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

BASE_CENTRE = (0.65, 0.0)  # x, y of the base (and of the slot's centre)
BASE_SIZE = (0.1, 0.2, 0.03)  # x, y, z: the slot runs along y, flush with the top
SLOT_WIDTH = 0.02  # along x
SLOT_DEPTH = 0.01
PEG_LENGTH = 0.02  # along y: the peg is clear of the slot at |displacement| >= 0.11
PEG_HEIGHT = 0.02  # 0.01 in the slot, 0.01 above the base's top
EXTRACTION = 0.1  # the displacement along y that counts as extracted (progress 1)
TARGETS = {"left": (0.55, 0.25), "right": (0.55, -0.25)}  # the red cubes, by the side they are on

PHYSICS_DT = 0.005


@dataclass(frozen=True)
class Controller:
    """The compliant task-space controller: a spring-damper per axis around a setpoint that the
    action moves, with velocity feed-forward so that the TCP tracks a commanded motion in free
    space and yields to contact (what a Cartesian impedance controller does)."""

    stiffness: float = 3000.0  # N/m, x and y
    stiffness_z: float = 5000.0  # N/m: holds the height
    damping_ratio: float = 1.0
    mass: float = 0.3  # kg: the moving mass (peg and gripper)
    preload: float = 2.0  # N: the peg's net weight, which presses it onto the slot's floor
    max_lead: float = 0.01  # m: the setpoint stays this close to the TCP (no wind-up)


def scene_xml(tolerance: float = 1e-3, controller: Controller = Controller()) -> str:
    """The MJCF text. `tolerance` is the slot's clearance around the peg along x (m)."""
    bx, by = BASE_CENTRE
    sx, sy, sz = (s / 2 for s in BASE_SIZE)
    floor_h = (BASE_SIZE[2] - SLOT_DEPTH) / 2  # half height of the part below the slot
    rail_w = (BASE_SIZE[0] - SLOT_WIDTH) / 4  # half width of each rail beside the slot
    rail_x = SLOT_WIDTH / 2 + rail_w
    slot_floor = BASE_SIZE[2] - SLOT_DEPTH
    peg = (SLOT_WIDTH - tolerance) / 2, PEG_LENGTH / 2, PEG_HEIGHT / 2
    peg_z = slot_floor + peg[2]
    c = controller
    kv = 2 * c.damping_ratio * np.sqrt(c.stiffness * c.mass)
    kv_z = 2 * c.damping_ratio * np.sqrt(c.stiffness_z * c.mass)
    # net weight = preload: the rest is gravity-compensated, as on a torque-controlled arm
    gravcomp = 1.0 - c.preload / (c.mass * 9.81)
    cubes = "\n".join(
        f'    <geom name="target_{side}" type="box" size="0.02 0.02 0.02" pos="{x} {y} 0.02" '
        f'rgba="0.85 0.1 0.1 1" contype="0" conaffinity="0"/>'
        for side, (x, y) in TARGETS.items()
    )
    return f"""
<mujoco model="hri_disassembly">
  <compiler angle="radian"/>
  <option timestep="{PHYSICS_DT}" integrator="implicitfast" cone="elliptic"/>
  <default>
    <!-- frictionless contacts: the peg's friction is Coulomb friction on its y joint, see
         physics.py; MuJoCo's convex contacts lift a sliding body at a rate of mu * speed -->
    <geom condim="1" solref="0.01 1" solimp="0.95 0.99 0.001"/>
  </default>
  <worldbody>
    <light pos="0.5 0 2" dir="0 0 -1"/>
    <geom name="table" type="plane" size="1.2 1.2 0.01" rgba="0.8 0.8 0.75 1" contype="0"
          conaffinity="0"/>
    <body name="base" pos="{bx} {by} 0">
      <geom name="base_floor" type="box" size="{sx} {sy} {floor_h}" pos="0 0 {floor_h}"
            rgba="0.4 0.4 0.45 1"/>
      <geom name="base_rail_back" type="box" size="{rail_w} {sy} {SLOT_DEPTH / 2}"
            pos="{-rail_x} 0 {slot_floor + SLOT_DEPTH / 2}" rgba="0.4 0.4 0.45 1"/>
      <geom name="base_rail_front" type="box" size="{rail_w} {sy} {SLOT_DEPTH / 2}"
            pos="{rail_x} 0 {slot_floor + SLOT_DEPTH / 2}" rgba="0.4 0.4 0.45 1"/>
    </body>
{cubes}
    <body name="tcp" pos="{bx} {by} {peg_z}" gravcomp="{gravcomp}">
      <joint name="x" type="slide" axis="1 0 0"/>
      <joint name="y" type="slide" axis="0 1 0"/>
      <joint name="z" type="slide" axis="0 0 1"/>
      <geom name="peg" type="box" size="{peg[0]} {peg[1]} {peg[2]}" mass="{c.mass}"
            rgba="0.9 0.6 0.1 1"/>
      <geom name="gripper" type="box" size="0.03 0.012 0.02" pos="0 0 {peg[2] + 0.02}"
            rgba="0.2 0.2 0.2 1" contype="0" conaffinity="0" mass="0.001"/>
      <site name="tcp" pos="0 0 {peg[2]}" size="0.003"/>
    </body>
    <body name="worker" mocap="true" pos="-0.45 0 0">
      <geom type="capsule" fromto="0 0 -0.85 0 0 0.55" size="0.15" rgba="0.2 0.4 0.8 0.4"
            contype="0" conaffinity="0"/>
    </body>
  </worldbody>
  <actuator>
    <position name="x" joint="x" kp="{c.stiffness}"/>
    <position name="y" joint="y" kp="{c.stiffness}"/>
    <position name="z" joint="z" kp="{c.stiffness_z}" kv="{kv_z}"/>
    <velocity name="vx" joint="x" kv="{kv}"/>
    <velocity name="vy" joint="y" kv="{kv}"/>
  </actuator>
</mujoco>
"""


def build_model(tolerance: float = 1e-3, controller: Controller = Controller()) -> mujoco.MjModel:
    return mujoco.MjModel.from_xml_string(scene_xml(tolerance, controller))
