# urban-4: Four UAVs in a wedge, moderate gusty wind, two cars and a crossing aircraft, reduced visibility.
# The demo mission: take-off, form up, a wedge through the waypoints (a no-fly zone on the direct leg), a
# movement detection and an operator request to inspect, UAV 1 home early on low battery, a change to a line
# formation for the last leg, return and landing.
# Local NED metres from the map's south-west corner (x north, y east, z down: z = -25 is 25 m up);
# sizes, heights and altitude bands are positive metres.  Schema: uav_node/world/scenario.py.
name: urban-4
description: Four UAVs in a wedge, moderate gusty wind, two cars and a crossing aircraft, reduced visibility.
map: {size_x: 100, size_y: 100}
buildings:
- {name: B1, x: 25, y: 25, size_x: 14, size_y: 14, height: 20}
- {name: B2, x: 25, y: 60, size_x: 12, size_y: 18, height: 22}
- {name: B3, x: 60, y: 25, size_x: 16, size_y: 12, height: 45}
- {name: B4, x: 60, y: 66, size_x: 14, size_y: 14, height: 28}
- {name: B5, x: 85, y: 40, size_x: 10, size_y: 20, height: 15}
- {name: B6, x: 45, y: 88, size_x: 18, size_y: 10, height: 50}
- {name: B7, x: 85, y: 80, size_x: 12, size_y: 12, height: 22}
# A 28 m mast ahead of the leader's pad, on the first leg: the swarm climbs over it (below the 30 m return altitude).
- {name: M1, x: 28, y: 39, size_x: 3, size_y: 3, height: 28}
no_fly_zones:
# NFZ-1 sits on the direct leg from waypoint 0 to waypoint 1: the swarm reroutes around it.
- name: NFZ-1
  box: {x: 50, y: 40, size_x: 4, size_y: 4}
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
# car-2's road starts east of the home pads (it used to run over the pad of UAV 2 at (20, 44)).
- name: car-2
  kind: ground_vehicle
  path:
  - [30, 45, -0.75]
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
wind:
  mean: [3.0, -2.0, 0]
  gusts: {sigma: 1.0, sigma_vertical: 0.3, tau_s: 2}
visibility_pct: 55
links:
  default: {latency_ms: 25, jitter_ms: 5, loss_pct: 1.0}
  parties:
    2: {latency_ms: 65, jitter_ms: 10, loss_pct: 1.0}
  uavs:
    3:
      0: {latency_ms: 80, jitter_ms: 20, loss_pct: 5.0}
swarm:
  size: 4
  homes:
  - [20.0, 38.0]
  - [20.0, 41.0]
  - [20.0, 44.0]
  - [20.0, 47.0]
  home_yaw_deg: 0
  # UAV 1 starts on a part-charged pack: it reaches the 30 % return reserve mid-mission and goes home alone.
  battery_pct: [100, 37, 100, 100]
mission:
  altitude: 25
  cruise_speed: 5
  rtl_altitude: 30
  waypoints:
  - [42, 42, -25]
  - [75, 45, -25]
  - [90, 60, -25]
  survey_area: {x: 75, y: 50, size_x: 30, size_y: 30}
  formation: {shape: wedge, spacing: 6, heading_deg: 0}
  # After the survey of waypoint 1 the swarm re-forms into a line abreast along the last leg (heading 45).
  formation_changes:
  - {after_waypoint: 1, shape: line, spacing: 6, heading_deg: 45}
  events:
  # Movement on car-1's road, south-east of waypoint 0.
  - t_s: 30
    kind: detection
    what: movement
    location: [46, 30]
  - t_s: 90
    kind: operator_inspect
    text: check the loading dock at (80, 58)
    location: [80, 58]
