# broken-link-middle: shipped scenario (see sim/scenario.py for the format)
name: broken-link-middle
seed: 0
segments: 6
duration_s: 16
faults:
- kind: broken_link
  servo: 10
  at_s: 5.0
expect:
  detected_segments:
  - 2
  detect_steps_max: 2
