"""Adapters from the rig's devices to the hardware contracts: UR10e (ur_rtde), D435i (pyrealsense2), SpaceMouse
(pyspacemouse). Each imports its device library only in ``connect()``, so nothing here loads one at import.
"""
