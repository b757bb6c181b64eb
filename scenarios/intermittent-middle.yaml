# intermittent-middle: shipped scenario (see sim/scenario.py for the format)
name: intermittent-middle
seed: 0
segments: 6
duration_s: 16
faults:
- kind: intermittent
  servo: 10
  fraction: 0.3
  at_s: 2.0
expect:
  detected_segments: []
