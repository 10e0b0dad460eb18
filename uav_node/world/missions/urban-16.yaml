# urban-16: Sixteen UAVs in a grid over the whole block, steady wind with gusts, all moving obstacles.
# Local NED metres from the map's south-west corner (x north, y east, z down: z = -25 is 25 m up);
# sizes, heights and altitude bands are positive metres.  Schema: uav_node/world/scenario.py.
name: urban-16
description: Sixteen UAVs in a grid over the whole block, steady wind with gusts, all moving obstacles.
map: {size_x: 100, size_y: 100}
buildings:
- {name: B1, x: 25, y: 25, size_x: 14, size_y: 14, height: 20}
- {name: B2, x: 25, y: 60, size_x: 12, size_y: 18, height: 22}
- {name: B3, x: 60, y: 25, size_x: 16, size_y: 12, height: 45}
- {name: B4, x: 60, y: 66, size_x: 14, size_y: 14, height: 28}
- {name: B5, x: 85, y: 40, size_x: 10, size_y: 20, height: 15}
- {name: B6, x: 45, y: 88, size_x: 18, size_y: 10, height: 50}
- {name: B7, x: 85, y: 80, size_x: 12, size_y: 12, height: 22}
no_fly_zones:
- name: NFZ-1
  box: {x: 80, y: 12, size_x: 12, size_y: 12}
  min_altitude: 0
  max_altitude: 120
- name: NFZ-2
  polygon:
  - [38, 68]
  - [50, 68]
  - [52, 78]
  - [40, 80]
  min_altitude: 0
  max_altitude: 60
dynamic_obstacles:
- name: car-1
  kind: ground_vehicle
  path:
  - [42, 2, -0.75]
  - [42, 80, -0.75]
  speed: 8.0
  loop: true
# car-2's road starts east of the home pads (it ran over them).
- name: car-2
  kind: ground_vehicle
  path:
  - [35, 45, -0.75]
  - [75, 45, -0.75]
  speed: 6.0
  loop: true
- name: crossing-1
  kind: crossing_aircraft
  path:
  - [0, 100, -40]
  - [100, 0, -40]
  speed: 10.0
  loop: true
- name: crossing-2
  kind: crossing_aircraft
  path:
  - [100, 48, -45]
  - [0, 48, -45]
  speed: 12.0
  loop: true
wind:
  mean: [5.0, 0.0, 0]
  gusts: {sigma: 1.5, sigma_vertical: 0.4, tau_s: 2}
visibility_pct: 80
links:
  default: {latency_ms: 30, jitter_ms: 8, loss_pct: 1.0}
  parties:
    2: {latency_ms: 70, jitter_ms: 16, loss_pct: 1.0}
  uavs:
    15:
      0: {latency_ms: 80, jitter_ms: 20, loss_pct: 5.0}
swarm:
  size: 16
  # The grid's layout at 3 m: UAV 0 (the leader, the grid's front-left corner) at the front-left pad, so
  # forming up only spreads the block out; clear of B1 and B2, and far enough from the map edge for the
  # rear rows (they started at x = 4..8, where the grid formed behind them lay outside the geofence).
  homes:
  - [29.0, 36.0]
  - [29.0, 39.0]
  - [29.0, 42.0]
  - [29.0, 45.0]
  - [26.0, 36.0]
  - [26.0, 39.0]
  - [26.0, 42.0]
  - [26.0, 45.0]
  - [23.0, 36.0]
  - [23.0, 39.0]
  - [23.0, 42.0]
  - [23.0, 45.0]
  - [20.0, 36.0]
  - [20.0, 39.0]
  - [20.0, 42.0]
  - [20.0, 45.0]
  home_yaw_deg: 0
mission:
  altitude: 25
  cruise_speed: 5
  rtl_altitude: 30
  waypoints:
  - [42, 42, -25]
  - [75, 45, -25]
  - [90, 60, -25]
  survey_area: {x: 75, y: 50, size_x: 30, size_y: 30}
  formation: {shape: grid, spacing: 5, heading_deg: 0}
  events:
  - t_s: 30
    kind: detection
    what: movement
    location: [70, 45]
  - t_s: 40
    kind: detection
    what: a person
    location: [90, 60]
