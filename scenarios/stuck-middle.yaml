# stuck-middle: shipped scenario (see sim/scenario.py for the format)
name: stuck-middle
seed: 0
segments: 6
duration_s: 16
faults:
- kind: stuck
  servo: 10
  at_s: 5.0
expect:
  detected_segments:
  - 2
  detect_cycles_max: 3
