# MD-NEX benchmark rules, version 1. Every result embeds the sha256 of this file.
# Changing a threshold or a definition is a major version bump (v2.yaml); old files stay.
# docs/benchmark.md gives the reason behind every value.
name: mdnex-rules
version: 1.0.0

rollout:                      # rear-axle kinematic bicycle, see mdnex/sim/bicycle.py
  dt_s: 0.1
  max_steer_rad: 0.6          # front-wheel angle clip, left positive
  max_accel_mps2: 4.0
  max_decel_mps2: 8.0
  v_max_mps: 30.0             # speed_norm 1.0 -> 30 m/s

episode:
  window_s: 8.0               # evaluation window: 81 frames at 10 Hz
  stride_s: 2.0               # one window every 2 s of log
  goal_lead_s: 2.0            # goal = logged pose this long before the window end (time slack)
  goal_station_tol_m: 2.0     # goal reached when s_goal - s_ego <= this ...
  goal_lateral_tol_m: 1.75    # ... and |lateral offset from the route| <= this
  goal_earliest_before_s: 2.0 # the goal test opens this long before the expert's goal time

query:
  every_frame_hz: 10.0        # query every frame unless the episode's camera is slower
  camera_frames_only_below: 0.9   # image share of frames below which only camera frames are queried

actions:
  steer_valid_abs_rad: 1.5707963267948966   # |steer| above this (or NaN/inf) is INVALID_OUTPUT
  speed_norm_min: 0.0
  speed_norm_max: 1.0
  range_tolerance: 1.0e-6
  latency_budget_s: 1.0       # per query, enforced by the evaluator through fail_episode

stale:                        # observation-drift trust region around the logged pose
  lateral_m: 1.0
  longitudinal_m: 4.0
  scale_speed0_mps: 1.4
  scale_span_mps: 9.6
  scale_min: 0.5

infractions:
  contact:
    severity: minor
  at_fault_collision:
    stopped_speed_mps: 0.05
    rear_bearing_deg: 150.0
    lateral_offset_m: 1.0     # ACTIVE_LATERAL is at fault beyond this offset from the route or off the drivable area
    vehicle_classes: [vehicle, bus, truck]
    vru_classes: [pedestrian, cyclist, motorcyclist, animal]
    object_classes: [barrier, traffic_cone, other]
    objects_major_count: 2    # the second at-fault object collision is major
  off_road:
    distance_m: 0.3
    raster_mpp: 0.1
    lane_half_width_m: 1.75   # drivable fallback for maps without drivable polygons
    severity: major
  wrong_way:
    window_s: 1.0
    minor_m: 2.0
    major_m: 6.0
    lane_half_width_m: 1.75
    heading_sectors: 16
    compatible_deg: 90.0
  red_light:
    red_states: [red]
    stop_half_width_m: 1.75
    severity: major
  overspeed:
    margin_mps: 2.23
    severity: minor
  no_progress:
    min_ratio: 0.2
    saturation_m: 2.0
    backward_m: 2.0
    severity: major
  off_route:
    lateral_m: 5.0
    severity: major
  timeout:
    severity: major
  invalid_output:
    severity: major

success:
  requires: goal_without_major

spl:
  saturation_m: 2.0

collision_rate:
  counts: [CONTACT, AT_FAULT_COLLISION, OFF_ROAD, WRONG_WAY, RED_LIGHT, OVERSPEED]

aggregation:
  bootstrap_resamples: 10000
  ci_level: 0.95
  cluster: log_id
  seed: 0
  macro_by: [source, tags]

open_loop:
  horizons_s: [1.0, 2.0, 3.0]
  sample_period_s: 0.5
