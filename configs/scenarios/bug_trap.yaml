# The paper's Fig. 2 "bug trap": a U-shaped obstacle opening away from the goal, so following the
# CLF alone drives the robot into the cup. The hybrid controller must explore around it.
name: bug_trap
description: U-shaped trap between start and goal (paper Fig. 2)
room: {half: 5.0, wall_thickness: 0.25}
start: [-3.5, 0.0, 0.0]
goal: [3.0, 0.0]
obstacles:
  - {type: box, centre: [-0.5, 0.0], size: [0.3, 3.0]}      # back of the cup, facing the robot
  - {type: box, centre: [-1.6, 1.35], size: [2.2, 0.3]}     # upper arm
  - {type: box, centre: [-1.6, -1.35], size: [2.2, 0.3]}    # lower arm
