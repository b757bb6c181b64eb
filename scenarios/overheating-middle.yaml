# overheating-middle: shipped scenario (see sim/scenario.py for the format)
name: overheating-middle
seed: 0
segments: 6
duration_s: 24
faults:
- kind: overheating
  servo: 10
  heat_w: 400.0
  at_s: 3.0
expect:
  detected_segments:
  - 2
