# Default world of `locus rehearse` (TurtleBot 3 scale): a 4 m room, a doorway between two boxes on
# the way to the goal. The ≈ 1 m gap leaves the Waffle Pi (0.22 m footprint, d_c = 0.32 m) ≈ 0.18 m
# each side; at 0.21–0.26 m/s the drive takes 10–15 s.
name: tb3_room
description: TurtleBot-scale rehearsal room — through the gap between two boxes to the goal
room: {half: 2.0, wall_thickness: 0.1}
start: [-1.4, 0.0, 0.0]
goal: [1.0, 0.0]
obstacles:
  - {type: box, centre: [-0.2, 0.75], size: [0.5, 0.4], yaw: 0.2}
  - {type: box, centre: [0.3, -0.75], size: [0.4, 0.4], yaw: -0.3}
