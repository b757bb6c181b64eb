# intermittent-tail: shipped scenario (see sim/scenario.py for the format)
name: intermittent-tail
seed: 0
segments: 6
duration_s: 16
faults:
- kind: intermittent
  servo: 2
  fraction: 0.3
  at_s: 2.0
expect:
  detected_segments: []
