"""Wire contracts of the MAGICIAN planner service: pydantic models, the msgpack array codec, key
expressions, error codes, geometric conventions and the protocol version.

Importing this package needs only numpy, pydantic and msgpack.
"""

from .action_space import ActionSpace, DroneGridSpace, GridIndex, PlanarSpace, PlanarState, snap_to_space
from .codec import ALLOWED_DTYPES, CodecError, decode_array, encode_array, pack, unpack
from .errors import ErrorBody, ErrorCode
from .geometry import (
    Box,
    Intrinsics,
    NDArray,
    PoseMatrix,
    angles_from_pose,
    check_rigid,
    depth_to_points,
    pixel_rays,
    look_direction,
    pose_from_angles,
)
from .keys import (
    ParsedKey,
    alive_key,
    parse_key,
    planner_prefix,
    procedure_key,
    queryable_key,
    session_key,
    status_key,
)
from .messages import (
    DEFAULT_SENSOR_INTRINSICS,
    MAX_DEPTH_PIXELS,
    PROCEDURES,
    Beam,
    CloseReply,
    CloseRequest,
    CreateSessionReply,
    CreateSessionRequest,
    HealthReply,
    HealthRequest,
    ListSessionsReply,
    ListSessionsRequest,
    ObserveReply,
    ObserveRequest,
    PlanParams,
    PlannerOptions,
    PlanRequest,
    PlanResult,
    PlanStats,
    PlanStatus,
    Reply,
    Request,
    ResetReply,
    ResetRequest,
    SessionInfo,
    SessionSpec,
    StateReply,
    StateRequest,
    check_depth_shape,
    error_details,
    validation_error_body,
)
from .version import PROTOCOL_VERSION

__all__ = [name for name in dir() if not name.startswith("_")]
