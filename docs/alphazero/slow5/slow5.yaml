evaluation:
  planning_time_scale: 5
