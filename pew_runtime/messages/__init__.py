"""What the runtime and the bridge exchange, as typed dataclasses, and their ROS 2 CDR codec.

Every payload on the wire is a ROS 2 message in CDR (docs/design.md section 6), so a ROS 2
robot behind zenoh-bridge-ros2dds or rmw_zenoh, ROS tools and rosbag2/MCAP recordings understand
it. The
byte-level work is done by the maintained ``rosbags`` typestore; this module maps between the
ROS field layout and small dataclasses the runtime reads. The exception is the control path's
hot operations (decode LaserScan, Odometry and Image, encode the JointState command):
:mod:`pew_runtime.cdr_fast` lays them out by hand, byte-identical to rosbags (tested), because
rosbags' generic path cost most of the runtime's latency budget; rosbags stays the reference
and takes every message the fast path does not.

* ``encode(msg) -> bytes`` and ``decode(Kind, data) -> Kind`` are the whole codec API.
* ``decode`` raises :class:`DecodeError` and nothing else, whatever bytes it is given: a robot
  sending garbage must be counted and reported, never crash a control loop.
* Decoded numpy arrays are zero-copy views into the payload, read-only when it is ``bytes``
  (copy to modify).
* Stamps are float seconds; on the wire they are ``builtin_interfaces/Time`` (sec, nanosec).
  A stamp on the nanosecond grid below ~4e6 s (sim time) round-trips exactly; ``wire_stamp``
  snaps any other float to what the receiver will see. Epoch stamps (~1.7e9 s) lose up to
  ~120 ns to float64 resolution on the first conversion and are stable after it, so compare
  stamps as decoded floats, not as the (sec, nanosec) a ROS driver sent.

By concern: :mod:`.types` (the dataclasses and errors), :mod:`.stamps` (time and heading on the
wire), :mod:`.ros` (conversion to and from rosbags objects), :mod:`.codec` (``encode``/``decode``),
:mod:`.validate` (problems against the spec), :mod:`.topics` (key expressions, ``keys()``, so
tools that never open a zenoh session can name topics). ``from pew_runtime.messages import X``
works for every name below. :mod:`pew_runtime.cdr_fast` imports the types and stamps only, and
the codec imports it: one way, no cycle.
"""

from pew_runtime.messages.codec import (
    decode,
    encode,
)
from pew_runtime.messages.ros import (
    MESSAGE_TYPES,
    TYPESTORE,
)
from pew_runtime.messages.stamps import (
    quaternion_to_yaw,
    stamp_to_time,
    time_to_stamp,
    wire_stamp,
    yaw_to_quaternion,
)
from pew_runtime.messages.topics import (
    TOPICS,
    Keys,
    keys,
    validate_namespace,
    validate_topic,
)
from pew_runtime.messages.types import (
    IMAGE_CHANNELS,
    WHEEL_JOINT_NAMES,
    Clock,
    DecodeError,
    DiagnosticLevel,
    Diagnostics,
    DiagnosticStatus,
    EncodeError,
    GoalPose,
    Image,
    Message,
    MessageError,
    Odometry,
    PewValues,
    Scan,
    Subgoal,
    TFMessage,
    Transform,
    Twist,
    TwistStamped,
    WheelCommand,
)
from pew_runtime.messages.validate import (
    MAX_POSITION_M,
    MAX_RANGE_M,
    MAX_SCAN_PERIODS,
    TWIST_MARGIN,
    validate_goal,
    validate_image,
    validate_odometry,
    validate_scan,
    validate_stamp,
)

__all__ = [
    "IMAGE_CHANNELS",
    "MAX_POSITION_M",
    "MAX_RANGE_M",
    "MAX_SCAN_PERIODS",
    "MESSAGE_TYPES",
    "TOPICS",
    "TWIST_MARGIN",
    "TYPESTORE",
    "WHEEL_JOINT_NAMES",
    "Clock",
    "DecodeError",
    "DiagnosticLevel",
    "DiagnosticStatus",
    "Diagnostics",
    "EncodeError",
    "GoalPose",
    "Image",
    "Keys",
    "Message",
    "MessageError",
    "Odometry",
    "PewValues",
    "Scan",
    "Subgoal",
    "TFMessage",
    "Transform",
    "Twist",
    "TwistStamped",
    "WheelCommand",
    "decode",
    "encode",
    "keys",
    "quaternion_to_yaw",
    "stamp_to_time",
    "time_to_stamp",
    "validate_goal",
    "validate_image",
    "validate_namespace",
    "validate_odometry",
    "validate_scan",
    "validate_stamp",
    "validate_topic",
    "wire_stamp",
    "yaw_to_quaternion",
]
