"""Planning and control: kinematics, gait, footsteps, COG and swing trajectories, joint commands.

Pure computation on numpy arrays: no I/O, no simulator, no global state.
"""
