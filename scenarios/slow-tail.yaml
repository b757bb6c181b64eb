# slow-tail: shipped scenario (see sim/scenario.py for the format)
name: slow-tail
seed: 0
segments: 6
duration_s: 16
faults:
- kind: slow
  servo: 2
  delay_s: 0.002
  at_s: 2.0
expect:
  detected_segments: []
