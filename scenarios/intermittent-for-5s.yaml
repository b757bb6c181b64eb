# intermittent-for-5s: 30 % of servo 10's replies (segment 2) are lost from 4 s for 5 s, then it
# answers again (the simulator clears the fault itself at 9 s on the shared clock). Harmless:
# the bus's retries recover the lost replies, no segment fails and the robot keeps its speed.
name: intermittent-for-5s
seed: 0
segments: 6
duration_s: 16
faults:
- kind: intermittent
  servo: 10
  fraction: 0.3
  at_s: 4.0
  duration_s: 5.0
expect:
  detected_segments: []
  false_positives_max: 0
  speed_mm_per_s_min: 100
