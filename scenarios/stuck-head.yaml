# stuck-head: the end segments of the two-motion gait never leave the wall (80 <-> 100 deg
# presses), so a stuck servo there is harmless in this gait: not detected, the speed holds.
name: stuck-head
seed: 0
segments: 6
duration_s: 16
faults:
- kind: stuck
  servo: 22
  at_s: 5.0
expect:
  detected_segments: []
  speed_mm_per_s_min: 100
