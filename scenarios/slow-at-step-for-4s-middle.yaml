# slow-at-step-for-4s-middle: servo 14's replies (segment 3) come late, near the timeout, from
# the beginning of gait step 6 for 4 s: a fault both at a step and for a while, handed to the
# simulator by the daemon with its duration. Harmless: nothing fails, the speed holds.
name: slow-at-step-for-4s-middle
seed: 0
segments: 6
duration_s: 16
faults:
- kind: slow
  servo: 14
  delay_s: 0.002
  at_step: 6
  duration_s: 4.0
expect:
  detected_segments: []
  false_positives_max: 0
  speed_mm_per_s_min: 100
