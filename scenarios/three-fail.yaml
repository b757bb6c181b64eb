# three-fail: shipped scenario (see sim/scenario.py for the format). The later faults come at
# gait steps (each a given number of steps into the walk, whatever the relearning runs before it).
name: three-fail
seed: 0
segments: 6
duration_s: 30
faults:
- kind: dead
  segment: 1
  at_s: 5.0
- kind: dead
  segment: 3
  at_step: 60
- kind: dead
  segment: 4
  at_step: 110
expect:
  detected_segments:
  - 1
  - 3
  - 4
  speed_after_mm_per_s_min: 1
