# urban-3: Three UAVs in a V, light breeze from the south-west, a car and a crossing aircraft.
# Local NED metres from the map's south-west corner (x north, y east, z down: z = -25 is 25 m up);
# sizes, heights and altitude bands are positive metres.  Schema: uav_node/world/scenario.py.
name: urban-3
description: Three UAVs in a V, light breeze from the south-west, a car and a crossing aircraft.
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
- name: crossing-1
  kind: crossing_aircraft
  path:
  - [0, 100, -40]
  - [100, 0, -40]
  speed: 10.0
  loop: true
wind:
  mean: [2.0, 1.0, 0]
  gusts: {sigma: 0.5, sigma_vertical: 0.2, tau_s: 2}
visibility_pct: 70
links:
  default: {latency_ms: 20, jitter_ms: 5, loss_pct: 0.5}
  parties:
    2: {latency_ms: 60, jitter_ms: 10, loss_pct: 0.5}
  uavs:
    2:
      0: {latency_ms: 80, jitter_ms: 20, loss_pct: 5.0}
swarm:
  size: 3
  homes:
  - [20.0, 38.0]
  - [20.0, 41.0]
  - [20.0, 44.0]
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
  formation: {shape: V, spacing: 6, heading_deg: 0}
  events:
  - t_s: 30
    kind: detection
    what: movement
    location: [70, 45]
  - t_s: 60
    kind: operator_monitor
    text: keep watch over the car park
    location: [80, 60]
    radius: 15
