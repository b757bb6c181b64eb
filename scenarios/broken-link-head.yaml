# broken-link-head: shipped scenario (see sim/scenario.py for the format)
name: broken-link-head
seed: 0
segments: 6
duration_s: 16
faults:
- kind: broken_link
  servo: 22
  at_s: 5.0
expect:
  detected_segments:
  - 5
  detect_steps_max: 2
