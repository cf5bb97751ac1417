# A two-environment project over the demo scene: run `make demo` first, then
#   ipmap build examples/project.yaml
# Paths are relative to this file.
output: ../project_out
defaults:
  resolution: 0.05
  export: {goals: costmap, image_size: [180, 320]}
environments:
  - name: garage
    input: ../demo_out/scene
  - name: garage_iplanner          # the same recording through iPlanner's own recipe
    input: ../demo_out/scene
    terrain: absolute
    cost_model: iplanner
  # A bag with its own topics and camera mounting:
  # - name: office
  #   input: bags/office.mcap
  #   pose_topic: tf
  #   extrinsic: [0.1, 0, 0.3, -0.5, 0.5, -0.5, 0.5]
  #   robot_radius: 0.4
