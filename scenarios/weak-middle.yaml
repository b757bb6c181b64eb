# weak-middle: shipped scenario (see sim/scenario.py for the format)
name: weak-middle
seed: 0
segments: 6
duration_s: 16
faults:
- kind: weak
  servo: 10
  factor: 0.3
  at_s: 5.0
expect:
  detected_segments:
  - 2
  detect_steps_max: 2
