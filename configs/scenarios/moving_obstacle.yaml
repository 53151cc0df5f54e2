# A circular obstacle crossing the robot's straight path and a box sliding along a loop: the
# discrete-time oCBF reacts to obstacles that move (paper §IV remark).
name: moving_obstacle
description: Crossing disc and a box on a waypoint loop
room: {half: 5.0, wall_thickness: 0.25}
start: [-4.0, -3.0, 0.6]
goal: [0.0, 0.0]
obstacles:
  - type: circle
    centre: [-2.0, 1.5]
    radius: 0.4
    motion: {velocity: [0.0, -0.6]}
  - type: box
    centre: [2.0, -2.0]
    size: [0.8, 0.8]
    motion: {path: [[2.0, 2.0], [-1.0, 2.0]], speed: 0.8}
  - {type: polygon, vertices: [[-3.5, 1.0], [-2.5, 2.5], [-4.0, 3.0]]}
