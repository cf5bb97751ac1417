# Export settings: goals sampled on the cost map, the kind a planner can learn avoidance from.
#   ipmap export-dataset demo_out/scene --map demo_out/map -o out/dataset --config examples/export.yaml
# Options on the command line override the file. Every setting, its default and its meaning:
#   ipmap config show export
goals: costmap
goals_per_frame: 5
goal_distance_m: [2.0, 8.0]
goal_max_bearing_deg: 45.0
image_size: [96, 160]      # small images train fast on a CPU
