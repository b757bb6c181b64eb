# stuck-at-step-middle: servo 10 (segment 2, a middle one) sticks just as gait step 10 begins.
# The harness gives the fault to the daemon (fault, at_step), which hands it to the simulator
# through its control socket in the cycle that step begins: the onset is that exact cycle.
name: stuck-at-step-middle
seed: 0
segments: 6
duration_s: 16
faults:
- kind: stuck
  servo: 10
  at_step: 10
expect:
  detected_segments:
  - 2
  detect_cycles_max: 3
  resume_s_max: 10
  speed_after_mm_per_s_min: 10
