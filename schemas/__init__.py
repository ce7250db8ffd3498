"""Wire contracts of the MAGICIAN planner service: pydantic models, the msgpack array codec, key
expressions, error codes, geometric conventions and the protocol version.

Importing this package needs only numpy, pydantic and msgpack.
"""

from .action_space import ActionSpace, DroneGridSpace, GridIndex, PlanarSpace, PlanarState, RobotSpace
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
    pose_from_angles,
)
from .keys import (
    DEFAULT_ENDPOINT,
    ENCODING,
    ParsedKey,
    alive_key,
    parse_key,
    planner_prefix,
    procedure_key,
    queryable_key,
    session_key,
)
from .messages import (
    DEFAULT_SENSOR_INTRINSICS,
    DEFAULT_OCCUPANCY_WEIGHTS,
    MODEL_DISCOUNT,
    OCCUPANCY_MODELS,
    ROBOT_DISCOUNT,
    STRATEGY_NAMES,
    PROCEDURES,
    Beam,
    CancelReply,
    CancelRequest,
    CloseReply,
    CloseRequest,
    CreateSessionReply,
    CreateSessionRequest,
    HealthReply,
    HealthRequest,
    ListSessionsReply,
    ListSessionsRequest,
    MetricsReply,
    MetricsRequest,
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
    SchemaReply,
    SchemaRequest,
    SessionRequest,
    SessionInfo,
    SessionSpec,
    StateReply,
    StateRequest,
    default_discount,
    error_details,
    validation_error_body,
)
from .observe import MAX_DEPTH_PIXELS, MoveReport, ObserveReply, ObserveRequest, check_depth_shape
from .point_cloud import MAX_CLOUD_POINTS
from .version import PROTOCOL_VERSION

__all__ = [name for name in dir() if not name.startswith("_")]
