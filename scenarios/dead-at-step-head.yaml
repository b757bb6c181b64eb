# dead-at-step-head: the head segment (5) dies just as gait step 12 begins (the daemon hands the
# fault to the simulator in that cycle; see sim/scenario.py). Found, walked around on five.
name: dead-at-step-head
seed: 0
segments: 6
duration_s: 16
faults:
- kind: dead
  segment: 5
  at_step: 12
expect:
  detected_segments:
  - 5
  detect_cycles_max: 3
  resume_s_max: 10
  speed_after_mm_per_s_min: 10
