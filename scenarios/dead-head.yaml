# dead-head: shipped scenario (see sim/scenario.py for the format)
name: dead-head
seed: 0
segments: 6
duration_s: 16
faults:
- kind: dead
  segment: 5
  at_s: 5.0
expect:
  detected_segments:
  - 5
  detect_cycles_max: 3
  resume_s_max: 10
  speed_after_mm_per_s_min: 10
