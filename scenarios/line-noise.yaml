# line-noise: shipped scenario (see sim/scenario.py for the format)
name: line-noise
seed: 0
segments: 6
duration_s: 30
faults:
- kind: line_corrupt
  probability: 0.01
  at_s: 1.0
expect:
  detected_segments: []
