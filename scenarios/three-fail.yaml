# three-fail: shipped scenario (see sim/scenario.py for the format)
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
  at_s: 60.0
- kind: dead
  segment: 4
  at_s: 120.0
expect:
  detected_segments:
  - 1
  - 3
  - 4
  speed_after_mm_per_s_min: 1
