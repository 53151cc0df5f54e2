# Default world of `locus sim` (paper profile): a 10 m room, three boxes between the start and the
# goal at the origin — the straight line is blocked, so the robot has to steer around a box.
name: sim_demo
description: Default `locus sim` world — drive around a box to the goal at the origin
room: {half: 5.0, wall_thickness: 0.25}
start: [-3.5, -2.5, 0.6]
goal: [0.0, 0.0]
obstacles:
  - {type: box, centre: [-1.7, -1.2], size: [1.0, 1.0], yaw: 0.3}
  - {type: box, centre: [1.5, -2.5], size: [1.5, 0.8]}
  - {type: box, centre: [-2.0, 2.0], size: [0.9, 1.6], yaw: -0.4}
