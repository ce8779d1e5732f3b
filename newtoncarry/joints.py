"""One robot's actuated joints, in action and observation order: plain constants, so that code
sizing networks or reading logs needs no simulator (``robot.py`` builds the joints they name)."""

LEG_NAMES = ("LF", "RF", "LH", "RH")
LEG_JOINTS = ("HAA", "HFE", "KFE")
ARM_JOINTS = ("arm_yaw", "arm_pitch", "arm_roll", "arm_elbow")
JOINT_NAMES = tuple(f"{leg}_{j}" for leg in LEG_NAMES for j in LEG_JOINTS) + ARM_JOINTS
"""The 16 actuated joints of one robot, in action/observation order."""
NUM_JOINTS = len(JOINT_NAMES)
NUM_LEG_JOINTS = len(LEG_NAMES) * len(LEG_JOINTS)
NUM_FEET = len(LEG_NAMES)
