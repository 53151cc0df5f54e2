# Two boxes with a 1 m gap on the straight line to the goal: the robot must thread the gap.
name: two_boxes
description: Thread a 1 m gap between two boxes
room: {half: 5.0, wall_thickness: 0.25}
start: [-4.0, 0.3, 0.0]
goal: [3.5, 0.0]
obstacles:
  - {type: box, centre: [0.0, 1.25], size: [1.0, 1.5]}
  - {type: box, centre: [0.0, -1.25], size: [1.0, 1.5], yaw: 0.2}
