"""Wire-compatible protobuf messages of the Waymo Open Dataset and tf.Example.

Field names, numbers, types and labels follow the public Waymo ``.proto`` files
(``scenario.proto``, ``map.proto``, ``dataset.proto``, ``label.proto``, ``keypoint.proto``,
``vector.proto``, ``compressed_lidar.proto``, ``camera_tokens.proto``) and TensorFlow's
``example.proto``/``feature.proto``, all proto2. The descriptors are built at import time
in a private descriptor pool, so no generated code or TensorFlow is needed and the
classes both parse and serialise (unknown fields are kept on round trips).

Full names match the official ones (``waymo.open_dataset.Scenario``, ``tensorflow.Example``).
"""

from __future__ import annotations

from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

_FDP = descriptor_pb2.FieldDescriptorProto
_SCALARS = {
    "double": _FDP.TYPE_DOUBLE, "float": _FDP.TYPE_FLOAT, "int32": _FDP.TYPE_INT32,
    "int64": _FDP.TYPE_INT64, "uint32": _FDP.TYPE_UINT32, "uint64": _FDP.TYPE_UINT64,
    "sint64": _FDP.TYPE_SINT64, "bool": _FDP.TYPE_BOOL, "string": _FDP.TYPE_STRING,
    "bytes": _FDP.TYPE_BYTES,
}
_LABELS = {"opt": _FDP.LABEL_OPTIONAL, "rep": _FDP.LABEL_REPEATED}


def _field(msg, name: str, number: int, ftype: str, label: str = "opt", packed: bool = False,
           oneof: int | None = None) -> None:
    """Add a field. ``ftype`` is a scalar name, ``M:.full.Name`` (message) or ``E:.full.Name`` (enum)."""
    f = msg.field.add(name=name, number=number, label=_LABELS[label])
    if ftype.startswith("M:"):
        f.type, f.type_name = _FDP.TYPE_MESSAGE, ftype[2:]
    elif ftype.startswith("E:"):
        f.type, f.type_name = _FDP.TYPE_ENUM, ftype[2:]
    else:
        f.type = _SCALARS[ftype]
    if packed:
        f.options.packed = True
    if oneof is not None:
        f.oneof_index = oneof


def _enum(parent, name: str, values: dict[str, int]) -> None:
    e = parent.enum_type.add(name=name)
    for k, v in values.items():
        e.value.add(name=k, number=v)


def _message(parent, name: str, fields: list[tuple], oneofs: tuple[str, ...] = (),
             extensions: bool = False):
    """Add a message with ``fields`` = [(name, number, ftype[, label[, packed[, oneof]]])]."""
    m = parent.message_type.add(name=name) if hasattr(parent, "message_type") else parent.nested_type.add(name=name)
    for o in oneofs:
        m.oneof_decl.add(name=o)
    for spec in fields:
        _field(m, *spec)
    if extensions:
        m.extension_range.add(start=1000, end=536870912)
    return m


W = ".waymo.open_dataset."
K = ".waymo.open_dataset.keypoints."


def _vector_file() -> descriptor_pb2.FileDescriptorProto:
    fd = descriptor_pb2.FileDescriptorProto(name="waymo_open_dataset/protos/vector.proto",
                                            package="waymo.open_dataset", syntax="proto2")
    _message(fd, "Vector2d", [("x", 1, "double"), ("y", 2, "double")])
    _message(fd, "Vector3d", [("x", 1, "double"), ("y", 2, "double"), ("z", 3, "double")])
    return fd


def _keypoint_file() -> descriptor_pb2.FileDescriptorProto:
    fd = descriptor_pb2.FileDescriptorProto(name="waymo_open_dataset/protos/keypoint.proto",
                                            package="waymo.open_dataset.keypoints", syntax="proto2",
                                            dependency=["waymo_open_dataset/protos/vector.proto"])
    _enum(fd, "KeypointType", {
        "KEYPOINT_TYPE_UNSPECIFIED": 0, "KEYPOINT_TYPE_NOSE": 1, "KEYPOINT_TYPE_LEFT_SHOULDER": 5,
        "KEYPOINT_TYPE_LEFT_ELBOW": 6, "KEYPOINT_TYPE_LEFT_WRIST": 7, "KEYPOINT_TYPE_LEFT_HIP": 8,
        "KEYPOINT_TYPE_LEFT_KNEE": 9, "KEYPOINT_TYPE_LEFT_ANKLE": 10, "KEYPOINT_TYPE_RIGHT_SHOULDER": 13,
        "KEYPOINT_TYPE_RIGHT_ELBOW": 14, "KEYPOINT_TYPE_RIGHT_WRIST": 15, "KEYPOINT_TYPE_RIGHT_HIP": 16,
        "KEYPOINT_TYPE_RIGHT_KNEE": 17, "KEYPOINT_TYPE_RIGHT_ANKLE": 18, "KEYPOINT_TYPE_FOREHEAD": 19,
        "KEYPOINT_TYPE_HEAD_CENTER": 20})
    _message(fd, "KeypointVisibility", [("is_occluded", 1, "bool")])
    _message(fd, "Keypoint2d", [("location_px", 1, "M:" + W + "Vector2d"),
                                ("visibility", 2, "M:" + K + "KeypointVisibility")], extensions=True)
    _message(fd, "Keypoint3d", [("location_m", 1, "M:" + W + "Vector3d"),
                                ("visibility", 2, "M:" + K + "KeypointVisibility")], extensions=True)
    _message(fd, "CameraKeypoint", [("type", 1, "E:" + K + "KeypointType"),
                                    ("keypoint_2d", 2, "M:" + K + "Keypoint2d"),
                                    ("keypoint_3d", 3, "M:" + K + "Keypoint3d")])
    _message(fd, "CameraKeypoints", [("keypoint", 1, "M:" + K + "CameraKeypoint", "rep")])
    _message(fd, "LaserKeypoint", [("type", 1, "E:" + K + "KeypointType"),
                                   ("keypoint_3d", 2, "M:" + K + "Keypoint3d")])
    _message(fd, "LaserKeypoints", [("keypoint", 1, "M:" + K + "LaserKeypoint", "rep")])
    return fd


def _map_messages(fd) -> None:
    """map.proto: static map features and traffic-signal states."""
    _message(fd, "MapPoint", [("x", 1, "double"), ("y", 2, "double"), ("z", 3, "double")])
    tsl = _message(fd, "TrafficSignalLaneState", [("lane", 1, "int64"),
                                                  ("state", 2, "E:" + W + "TrafficSignalLaneState.State"),
                                                  ("stop_point", 3, "M:" + W + "MapPoint")])
    _enum(tsl, "State", {"LANE_STATE_UNKNOWN": 0, "LANE_STATE_ARROW_STOP": 1, "LANE_STATE_ARROW_CAUTION": 2,
                         "LANE_STATE_ARROW_GO": 3, "LANE_STATE_STOP": 4, "LANE_STATE_CAUTION": 5,
                         "LANE_STATE_GO": 6, "LANE_STATE_FLASHING_STOP": 7, "LANE_STATE_FLASHING_CAUTION": 8})
    _message(fd, "DynamicState", [("timestamp_seconds", 1, "double"),
                                  ("lane_states", 2, "M:" + W + "TrafficSignalLaneState", "rep")])
    _message(fd, "BoundarySegment", [("lane_start_index", 1, "int32"), ("lane_end_index", 2, "int32"),
                                     ("boundary_feature_id", 3, "int64"),
                                     ("boundary_type", 4, "E:" + W + "RoadLine.RoadLineType")])
    _message(fd, "LaneNeighbor", [("feature_id", 1, "int64"), ("self_start_index", 2, "int32"),
                                  ("self_end_index", 3, "int32"), ("neighbor_start_index", 4, "int32"),
                                  ("neighbor_end_index", 5, "int32"),
                                  ("boundaries", 6, "M:" + W + "BoundarySegment", "rep")])
    lane = _message(fd, "LaneCenter", [
        ("speed_limit_mph", 1, "double"), ("type", 2, "E:" + W + "LaneCenter.LaneType"),
        ("interpolating", 3, "bool"), ("polyline", 8, "M:" + W + "MapPoint", "rep"),
        ("entry_lanes", 9, "int64", "rep", True), ("exit_lanes", 10, "int64", "rep", True),
        ("left_neighbors", 11, "M:" + W + "LaneNeighbor", "rep"),
        ("right_neighbors", 12, "M:" + W + "LaneNeighbor", "rep"),
        ("left_boundaries", 13, "M:" + W + "BoundarySegment", "rep"),
        ("right_boundaries", 14, "M:" + W + "BoundarySegment", "rep")])
    _enum(lane, "LaneType", {"TYPE_UNDEFINED": 0, "TYPE_FREEWAY": 1, "TYPE_SURFACE_STREET": 2,
                             "TYPE_BIKE_LANE": 3})
    edge = _message(fd, "RoadEdge", [("type", 1, "E:" + W + "RoadEdge.RoadEdgeType"),
                                     ("polyline", 2, "M:" + W + "MapPoint", "rep")])
    _enum(edge, "RoadEdgeType", {"TYPE_UNKNOWN": 0, "TYPE_ROAD_EDGE_BOUNDARY": 1, "TYPE_ROAD_EDGE_MEDIAN": 2})
    line = _message(fd, "RoadLine", [("type", 1, "E:" + W + "RoadLine.RoadLineType"),
                                     ("polyline", 2, "M:" + W + "MapPoint", "rep")])
    _enum(line, "RoadLineType", {
        "TYPE_UNKNOWN": 0, "TYPE_BROKEN_SINGLE_WHITE": 1, "TYPE_SOLID_SINGLE_WHITE": 2,
        "TYPE_SOLID_DOUBLE_WHITE": 3, "TYPE_BROKEN_SINGLE_YELLOW": 4, "TYPE_BROKEN_DOUBLE_YELLOW": 5,
        "TYPE_SOLID_SINGLE_YELLOW": 6, "TYPE_SOLID_DOUBLE_YELLOW": 7, "TYPE_PASSING_DOUBLE_YELLOW": 8})
    _message(fd, "StopSign", [("lane", 1, "int64", "rep"), ("position", 2, "M:" + W + "MapPoint")])
    for name in ("Crosswalk", "SpeedBump", "Driveway"):
        _message(fd, name, [("polygon", 1, "M:" + W + "MapPoint", "rep")])
    _message(fd, "MapFeature", [
        ("id", 1, "int64"), ("lane", 3, "M:" + W + "LaneCenter", "opt", False, 0),
        ("road_line", 4, "M:" + W + "RoadLine", "opt", False, 0),
        ("road_edge", 5, "M:" + W + "RoadEdge", "opt", False, 0),
        ("stop_sign", 7, "M:" + W + "StopSign", "opt", False, 0),
        ("crosswalk", 8, "M:" + W + "Crosswalk", "opt", False, 0),
        ("speed_bump", 9, "M:" + W + "SpeedBump", "opt", False, 0),
        ("driveway", 10, "M:" + W + "Driveway", "opt", False, 0)], oneofs=("feature_data",))
    _message(fd, "Map", [("map_features", 1, "M:" + W + "MapFeature", "rep"),
                         ("dynamic_states", 2, "M:" + W + "DynamicState", "rep")])


def _label_messages(fd) -> None:
    """label.proto."""
    label = _message(fd, "Label", [
        ("box", 1, "M:" + W + "Label.Box"), ("metadata", 2, "M:" + W + "Label.Metadata"),
        ("type", 3, "E:" + W + "Label.Type"), ("id", 4, "string"),
        ("detection_difficulty_level", 5, "E:" + W + "Label.DifficultyLevel"),
        ("tracking_difficulty_level", 6, "E:" + W + "Label.DifficultyLevel"),
        ("num_lidar_points_in_box", 7, "int32"),
        ("laser_keypoints", 8, "M:" + K + "LaserKeypoints", "opt", False, 0),
        ("camera_keypoints", 9, "M:" + K + "CameraKeypoints", "opt", False, 0),
        ("association", 10, "M:" + W + "Label.Association"), ("most_visible_camera_name", 11, "string"),
        ("camera_synced_box", 12, "M:" + W + "Label.Box"), ("num_top_lidar_points_in_box", 13, "int32")],
        oneofs=("keypoints_oneof",))
    box = _message(label, "Box", [("center_x", 1, "double"), ("center_y", 2, "double"),
                                  ("center_z", 3, "double"), ("width", 4, "double"), ("length", 5, "double"),
                                  ("height", 6, "double"), ("heading", 7, "double")])
    _enum(box, "Type", {"TYPE_UNKNOWN": 0, "TYPE_3D": 1, "TYPE_2D": 2, "TYPE_AA_2D": 3})
    _message(label, "Metadata", [("speed_x", 1, "double"), ("speed_y", 2, "double"), ("accel_x", 3, "double"),
                                 ("accel_y", 4, "double"), ("speed_z", 5, "double"), ("accel_z", 6, "double")])
    _message(label, "Association", [("laser_object_id", 1, "string")])
    _enum(label, "Type", {"TYPE_UNKNOWN": 0, "TYPE_VEHICLE": 1, "TYPE_PEDESTRIAN": 2, "TYPE_SIGN": 3,
                          "TYPE_CYCLIST": 4})
    _enum(label, "DifficultyLevel", {"UNKNOWN": 0, "LEVEL_1": 1, "LEVEL_2": 2})
    _message(fd, "Polygon2dProto", [("x", 1, "double", "rep"), ("y", 2, "double", "rep"), ("id", 3, "string")])


def _dataset_messages(fd) -> None:
    """dataset.proto: the perception Frame and its parts."""
    _message(fd, "MatrixShape", [("dims", 1, "int32", "rep")])
    _message(fd, "MatrixFloat", [("data", 1, "float", "rep", True), ("shape", 2, "M:" + W + "MatrixShape")])
    _message(fd, "MatrixInt32", [("data", 1, "int32", "rep", True), ("shape", 2, "M:" + W + "MatrixShape")])
    cam = _message(fd, "CameraName", [])
    _enum(cam, "Name", {"UNKNOWN": 0, "FRONT": 1, "FRONT_LEFT": 2, "FRONT_RIGHT": 3, "SIDE_LEFT": 4,
                        "SIDE_RIGHT": 5, "REAR_LEFT": 6, "REAR": 7, "REAR_RIGHT": 8})
    las = _message(fd, "LaserName", [])
    _enum(las, "Name", {"UNKNOWN": 0, "TOP": 1, "FRONT": 2, "SIDE_LEFT": 3, "SIDE_RIGHT": 4, "REAR": 5})
    _message(fd, "Transform", [("transform", 1, "double", "rep")])
    _message(fd, "Velocity", [("v_x", 1, "float"), ("v_y", 2, "float"), ("v_z", 3, "float"),
                              ("w_x", 4, "double"), ("w_y", 5, "double"), ("w_z", 6, "double")])
    cc = _message(fd, "CameraCalibration", [
        ("name", 1, "E:" + W + "CameraName.Name"), ("intrinsic", 2, "double", "rep"),
        ("extrinsic", 3, "M:" + W + "Transform"), ("width", 4, "int32"), ("height", 5, "int32"),
        ("rolling_shutter_direction", 6, "E:" + W + "CameraCalibration.RollingShutterReadOutDirection")])
    _enum(cc, "RollingShutterReadOutDirection", {"UNKNOWN": 0, "TOP_TO_BOTTOM": 1, "LEFT_TO_RIGHT": 2,
                                                 "BOTTOM_TO_TOP": 3, "RIGHT_TO_LEFT": 4, "GLOBAL_SHUTTER": 5})
    _message(fd, "LaserCalibration", [
        ("name", 1, "E:" + W + "LaserName.Name"), ("beam_inclinations", 2, "double", "rep"),
        ("beam_inclination_min", 3, "double"), ("beam_inclination_max", 4, "double"),
        ("extrinsic", 5, "M:" + W + "Transform")])
    ctx = _message(fd, "Context", [
        ("name", 1, "string"), ("camera_calibrations", 2, "M:" + W + "CameraCalibration", "rep"),
        ("laser_calibrations", 3, "M:" + W + "LaserCalibration", "rep"), ("stats", 4, "M:" + W + "Context.Stats")])
    stats = _message(ctx, "Stats", [
        ("laser_object_counts", 1, "M:" + W + "Context.Stats.ObjectCount", "rep"),
        ("time_of_day", 2, "string"), ("location", 3, "string"), ("weather", 4, "string"),
        ("camera_object_counts", 5, "M:" + W + "Context.Stats.ObjectCount", "rep")])
    _message(stats, "ObjectCount", [("type", 1, "E:" + W + "Label.Type"), ("count", 2, "int32")])
    _message(fd, "RangeImage", [
        ("range_image", 1, "M:" + W + "MatrixFloat"), ("range_image_compressed", 2, "bytes"),
        ("camera_projection_compressed", 3, "bytes"), ("range_image_pose_compressed", 4, "bytes"),
        ("range_image_flow_compressed", 5, "bytes"), ("segmentation_label_compressed", 6, "bytes")])
    seg = _message(fd, "CameraSegmentationLabel", [
        ("panoptic_label_divisor", 1, "int32"), ("panoptic_label", 2, "bytes"),
        ("instance_id_to_global_id_mapping", 3,
         "M:" + W + "CameraSegmentationLabel.InstanceIDToGlobalIDMapping", "rep"),
        ("sequence_id", 4, "string"), ("num_cameras_covered", 5, "bytes")])
    _message(seg, "InstanceIDToGlobalIDMapping", [("local_instance_id", 1, "int32"),
                                                  ("global_instance_id", 2, "int32"), ("is_tracked", 3, "bool")])
    _message(fd, "CameraImage", [
        ("name", 1, "E:" + W + "CameraName.Name"), ("image", 2, "bytes"), ("pose", 3, "M:" + W + "Transform"),
        ("velocity", 4, "M:" + W + "Velocity"), ("pose_timestamp", 5, "double"), ("shutter", 6, "double"),
        ("camera_trigger_time", 7, "double"), ("camera_readout_done_time", 8, "double"),
        ("camera_segmentation_label", 10, "M:" + W + "CameraSegmentationLabel")])
    _message(fd, "CameraLabels", [("name", 1, "E:" + W + "CameraName.Name"),
                                  ("labels", 2, "M:" + W + "Label", "rep")])
    _message(fd, "Laser", [("name", 1, "E:" + W + "LaserName.Name"), ("ri_return1", 2, "M:" + W + "RangeImage"),
                           ("ri_return2", 3, "M:" + W + "RangeImage")])
    _message(fd, "Frame", [
        ("context", 1, "M:" + W + "Context"), ("timestamp_micros", 2, "int64"), ("pose", 3, "M:" + W + "Transform"),
        ("images", 4, "M:" + W + "CameraImage", "rep"), ("lasers", 5, "M:" + W + "Laser", "rep"),
        ("laser_labels", 6, "M:" + W + "Label", "rep"), ("no_label_zones", 7, "M:" + W + "Polygon2dProto", "rep"),
        ("camera_labels", 8, "M:" + W + "CameraLabels", "rep"),
        ("projected_lidar_labels", 9, "M:" + W + "CameraLabels", "rep"),
        ("map_features", 10, "M:" + W + "MapFeature", "rep"), ("map_pose_offset", 11, "M:" + W + "Vector3d")],
        extensions=True)


def _lidar_token_messages(fd) -> None:
    """compressed_lidar.proto and camera_tokens.proto (WOMD sensor add-ons)."""
    _message(fd, "CompressedRangeImage", [("range_image_delta_compressed", 1, "bytes"),
                                          ("range_image_pose_delta_compressed", 4, "bytes")])
    _message(fd, "Metadata", [("shape", 1, "int32", "rep"), ("quant_precision", 2, "float", "rep")])
    _message(fd, "DeltaEncodedData", [("residual", 1, "sint64", "rep", True), ("mask", 2, "uint32", "rep", True),
                                      ("metadata", 3, "M:" + W + "Metadata")])
    _message(fd, "CompressedLaser", [("name", 1, "E:" + W + "LaserName.Name"),
                                     ("ri_return1", 2, "M:" + W + "CompressedRangeImage"),
                                     ("ri_return2", 3, "M:" + W + "CompressedRangeImage")])
    _message(fd, "CompressedFrameLaserData", [
        ("lasers", 1, "M:" + W + "CompressedLaser", "rep"),
        ("laser_calibrations", 2, "M:" + W + "LaserCalibration", "rep"), ("pose", 3, "M:" + W + "Transform")])
    _message(fd, "CameraTokens", [("camera_name", 1, "E:" + W + "CameraName.Name"),
                                  ("tokens", 2, "uint32", "rep", True)])
    _message(fd, "FrameCameraTokens", [("camera_tokens", 1, "M:" + W + "CameraTokens", "rep")])


def _scenario_messages(fd) -> None:
    """scenario.proto: the WOMD Scenario."""
    _message(fd, "ObjectState", [
        ("center_x", 2, "double"), ("center_y", 3, "double"), ("center_z", 4, "double"),
        ("length", 5, "float"), ("width", 6, "float"), ("height", 7, "float"), ("heading", 8, "float"),
        ("velocity_x", 9, "float"), ("velocity_y", 10, "float"), ("valid", 11, "bool")])
    tr = _message(fd, "Track", [("id", 1, "int32"), ("object_type", 2, "E:" + W + "Track.ObjectType"),
                                ("states", 3, "M:" + W + "ObjectState", "rep")])
    _enum(tr, "ObjectType", {"TYPE_UNSET": 0, "TYPE_VEHICLE": 1, "TYPE_PEDESTRIAN": 2, "TYPE_CYCLIST": 3,
                             "TYPE_OTHER": 4})
    _message(fd, "DynamicMapState", [("lane_states", 1, "M:" + W + "TrafficSignalLaneState", "rep")])
    rp = _message(fd, "RequiredPrediction", [("track_index", 1, "int32"),
                                             ("difficulty", 2, "E:" + W + "RequiredPrediction.DifficultyLevel")])
    _enum(rp, "DifficultyLevel", {"NONE": 0, "LEVEL_1": 1, "LEVEL_2": 2})
    sc = _message(fd, "Scenario", [
        ("timestamps_seconds", 1, "double", "rep"), ("tracks", 2, "M:" + W + "Track", "rep"),
        ("objects_of_interest", 4, "int32", "rep"), ("scenario_id", 5, "string"),
        ("sdc_track_index", 6, "int32"), ("dynamic_map_states", 7, "M:" + W + "DynamicMapState", "rep"),
        ("map_features", 8, "M:" + W + "MapFeature", "rep"), ("current_time_index", 10, "int32"),
        ("tracks_to_predict", 11, "M:" + W + "RequiredPrediction", "rep"),
        ("compressed_frame_laser_data", 12, "M:" + W + "CompressedFrameLaserData", "rep"),
        ("frame_camera_tokens", 13, "M:" + W + "FrameCameraTokens", "rep")])
    sc.reserved_range.add(start=9, end=10)


def _waymo_file() -> descriptor_pb2.FileDescriptorProto:
    fd = descriptor_pb2.FileDescriptorProto(
        name="mdnex/waymo_open_dataset.proto", package="waymo.open_dataset", syntax="proto2",
        dependency=["waymo_open_dataset/protos/vector.proto", "waymo_open_dataset/protos/keypoint.proto"])
    _map_messages(fd)
    _label_messages(fd)
    _dataset_messages(fd)
    _lidar_token_messages(fd)
    _scenario_messages(fd)
    return fd


def _example_file() -> descriptor_pb2.FileDescriptorProto:
    """tensorflow/core/example/{feature,example}.proto."""
    T = ".tensorflow."
    fd = descriptor_pb2.FileDescriptorProto(name="mdnex/tf_example.proto", package="tensorflow", syntax="proto3")
    _message(fd, "BytesList", [("value", 1, "bytes", "rep")])
    _message(fd, "FloatList", [("value", 1, "float", "rep", True)])
    _message(fd, "Int64List", [("value", 1, "int64", "rep", True)])
    _message(fd, "Feature", [("bytes_list", 1, "M:" + T + "BytesList", "opt", False, 0),
                             ("float_list", 2, "M:" + T + "FloatList", "opt", False, 0),
                             ("int64_list", 3, "M:" + T + "Int64List", "opt", False, 0)], oneofs=("kind",))
    feats = _message(fd, "Features", [("feature", 1, "M:" + T + "Features.FeatureEntry", "rep")])
    entry = _message(feats, "FeatureEntry", [("key", 1, "string"), ("value", 2, "M:" + T + "Feature")])
    entry.options.map_entry = True
    _message(fd, "Example", [("features", 1, "M:" + T + "Features")])
    return fd


POOL = descriptor_pool.DescriptorPool()
for _fd in (_vector_file(), _keypoint_file(), _waymo_file(), _example_file()):
    POOL.Add(_fd)


def message_class(full_name: str):
    """The message class of a full proto name, e.g. ``waymo.open_dataset.Scenario``."""
    return message_factory.GetMessageClass(POOL.FindMessageTypeByName(full_name))


def _w(name: str):
    return message_class("waymo.open_dataset." + name)


# --- scenario.proto / map.proto --------------------------------------------------------
Scenario = _w("Scenario")
Track = _w("Track")
ObjectState = _w("ObjectState")
RequiredPrediction = _w("RequiredPrediction")
DynamicMapState = _w("DynamicMapState")
TrafficSignalLaneState = _w("TrafficSignalLaneState")
MapFeature = _w("MapFeature")
MapPoint = _w("MapPoint")
LaneCenter = _w("LaneCenter")
LaneNeighbor = _w("LaneNeighbor")
BoundarySegment = _w("BoundarySegment")
RoadLine = _w("RoadLine")
RoadEdge = _w("RoadEdge")
StopSign = _w("StopSign")
Crosswalk = _w("Crosswalk")
SpeedBump = _w("SpeedBump")
Driveway = _w("Driveway")
Map = _w("Map")
DynamicState = _w("DynamicState")
CompressedFrameLaserData = _w("CompressedFrameLaserData")
FrameCameraTokens = _w("FrameCameraTokens")
CameraTokens = _w("CameraTokens")
# --- dataset.proto / label.proto -------------------------------------------------------
Frame = _w("Frame")
Context = _w("Context")
CameraImage = _w("CameraImage")
CameraCalibration = _w("CameraCalibration")
LaserCalibration = _w("LaserCalibration")
CameraLabels = _w("CameraLabels")
CameraSegmentationLabel = _w("CameraSegmentationLabel")
CameraName = _w("CameraName")
LaserName = _w("LaserName")
Laser = _w("Laser")
RangeImage = _w("RangeImage")
MatrixFloat = _w("MatrixFloat")
MatrixInt32 = _w("MatrixInt32")
Transform = _w("Transform")
Velocity = _w("Velocity")
Label = _w("Label")
Polygon2dProto = _w("Polygon2dProto")
Vector2d = _w("Vector2d")
Vector3d = _w("Vector3d")
# --- tensorflow example.proto ----------------------------------------------------------
Example = message_class("tensorflow.Example")
Features = message_class("tensorflow.Features")
Feature = message_class("tensorflow.Feature")
BytesList = message_class("tensorflow.BytesList")
FloatList = message_class("tensorflow.FloatList")
Int64List = message_class("tensorflow.Int64List")


def enum_names(message_cls, enum_name: str) -> dict[int, str]:
    """Number -> name of an enum nested in ``message_cls`` (e.g. ``Track, "ObjectType"``)."""
    return {v.number: v.name for v in message_cls.DESCRIPTOR.enum_types_by_name[enum_name].values}


def enum_value(message_cls, enum_name: str, value_name: str) -> int:
    """Number of an enum value by name (e.g. ``Track, "ObjectType", "TYPE_VEHICLE"`` -> 1)."""
    return message_cls.DESCRIPTOR.enum_types_by_name[enum_name].values_by_name[value_name].number


__all__ = [n for n in dir() if n[:1].isupper() and n not in ("W", "K", "POOL")] + [
    "POOL", "message_class", "enum_names", "enum_value"]
