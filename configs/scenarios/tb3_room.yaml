# Default world of `locus rehearse` (TurtleBot 3 scale): a 4 m room, the start in one corner, the goal
# in the opposite one, a box and a pillar across the straight line. The gaps (≥ 0.9 m) leave the
# Waffle Pi's 0.22 m footprint plus its 0.32 m margin room to pass; at 0.21–0.26 m/s the robot needs
# 20–30 s.
name: tb3_room
description: TurtleBot-scale rehearsal room — around a box and a pillar to the far corner
room: {half: 2.0, wall_thickness: 0.1}
start: [-1.4, -1.3, 0.4]
goal: [1.3, 1.2]
obstacles:
  - {type: box, centre: [-0.2, -0.1], size: [0.45, 0.45], yaw: 0.4}
  - {type: circle, centre: [0.9, 0.3], radius: 0.15}
