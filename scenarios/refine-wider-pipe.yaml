# refine-wider-pipe: the model is wrong about the world (online refinement).
# The onboard model (model.course) says 250 mm; the pipe is 270 mm. The tail dies at 3 s, the
# relearning run in the model keeps the two-motion gait over segments 1-5, which on this wall
# barely moves; refinement must find a faster gait from measured steps and switch to it.
name: refine-wider-pipe
seed: 0
segments: 6
duration_s: 200
course:
  wall_width_mm: 270
  friction: 0.5
faults:
- kind: dead
  segment: 0
  at_s: 3.0
expect:
  detected_segments: [0]
  refinements_min: 1
  speed_end_mm_per_s_min: 15
