"""imu_driver: CAN protocol, Pyboard firmware, bridge nodes and the simulated rig of marcha.

It is also the base package of the workspace: :mod:`imu_driver.contract` (segment,
topic, frame and joint definitions) and :mod:`imu_driver.rotations` (quaternion order)
are used by every other package.
"""
