# MD-NEX benchmark rules, version 2. Every result embeds the sha256 of this file.
# v2 measures driving, not log replay: models see the navigation route (map lanes, not the
# logged path), CAN computed from the simulated state, and the latest camera image at every
# 10 Hz step; success is reaching the goal place at any time. v1.yaml stays runnable.
# docs/benchmark.md gives the reason behind every value.
name: mdnex-rules
version: 2.0.0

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
  goal_station_tol_m: 2.0     # goal band: |s_goal - s_ego| <= this along the navigation route ...
  goal_lateral_tol_m: 1.75    # ... and |lateral offset from the route| <= this, at any step
  goal_stationary_below_m: 5.0  # stop goal below this route length: come within goal_station_tol_m of the goal
                                # position and stay there up to the goal time (time limit - goal_lead_s)

query:
  every_frame_hz: 10.0        # every step, on every episode; the camera is the latest image, however old

observations:                 # what a non-privileged plugin reads (mdnex/sim/contract.py, docs/plugins.md)
  route: navigation           # map-matched lane centrelines to the goal, never the logged path
  can: simulated              # CAN channels computed from the simulated state, never logged CAN
  camera: latest              # latest logged image at or before the simulated time, with its age
  can_steering_ratio: 15.0    # steering-wheel angle = front-wheel angle x this (vehicles without their own)

navigation:                   # map matching of the logged path to the lane graph (mdnex/geometry/navroute.py)
  sample_m: 2.0
  max_distance_m: 2.5
  max_heading_deg: 50.0
  sigma_m: 0.75
  lane_change_cost: 4.0
  lane_change_m: 12.0
  max_route_offset_m: 3.0     # a matched route farther than this from the log falls back
  fallback_spacing_m: 5.0     # fallback: the logged path decimated to this and smoothed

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
    lateral_m: 5.0            # from the navigation route's centreline: its lane plus the adjacent one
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
