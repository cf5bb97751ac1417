# Map settings for a robot larger than the defaults assume, on noisier depth:
#   ipmap build-cost-map demo_out/scene -o out/map --config examples/map.yaml --robot-height 0.9
# Options on the command line override the file. Every setting, its default and its meaning:
#   ipmap config show map
resolution: 0.1            # short names as on the command line ...
robot_radius: 0.4
terrain:                   # ... or the full sections
  mode: relative
  obstacle_height_m: 0.15  # lower kerbs and clutter count as obstacles
cost:
  inflation_m: 0.6         # keep further away from walls
  min_obstacle_points: 2   # a cell needs two points to be an obstacle (noise)
fusion:
  max_depth_m: 8.0         # far depth is the noisiest
