"""The compliance link to the KUKA LBR iiwa (docs/iiwa.md): Cartesian setpoints,
measured TCP pose and external force, status, safety and heartbeat as CAN FD frames over
python-can (`frames`), the robot end with its safety behaviour simulated on the MuJoCo physics
(`robot`), the controller end and the simulation's physics over the link (`link`), and the
paper's Table 3 protocol against the simulated robot (`table3`).
"""
