# two-fail: shipped scenario (see sim/scenario.py for the format). The second fault comes at a
# gait step (a given number of steps into the walk, whatever the relearning run before it).
name: two-fail
seed: 0
segments: 6
duration_s: 30
faults:
- kind: dead
  segment: 2
  at_s: 5.0
- kind: dead
  segment: 4
  at_step: 60
expect:
  detected_segments:
  - 2
  - 4
  speed_after_mm_per_s_min: 5
