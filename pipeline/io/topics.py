"""The topic names of a log (the log contract's, `pipeline.io.contracts`), in a module that imports
nothing: a command's option defaults need them without the contracts' pydantic and Arrow."""
from __future__ import annotations

TOPIC_IMAGE = "/camera/image/compressed"
TOPIC_CAMERA_INFO = "/camera/camera_info"
TOPIC_COMMAND = "/arm/joint_command"
TOPIC_JOINT_STATE = "/arm/joint_state"
TOPIC_GROUND_TRUTH = "/fiducials/ground_truth"
TOPIC_OBSERVED = "/fiducials/observed"
TOPIC_EVENTS = "/scenario/events"
TOPIC_WAYPOINTS = "/control/waypoints"  # following logs: one JSON record per commanded step (recorder follow)
TOPIC_TARGET = "/control/target"  # following logs: the waypoint as a PoseStamped, for viewers
# for viewers (Foxglove's 3D panel): the arm's link frames from its URDF and the measured joint states
TOPIC_TF = "/tf"
TOPIC_TF_STATIC = "/tf_static"
TOPIC_ROBOT_DESCRIPTION = "/robot_description"
