# The mopping task's pass mark (kinova_bcil.tasks.spec.TaskSpec): what a play run must do and how it is measured.
# bcil play, demo and evaluate read this file (--task FILE for another); every report embeds it with its version
# and fingerprint. The `strict` section is the pass mark of earlier reports, judged beside this one.
version: "2"
task: mopping
demonstration_duration: 58.0  # s: the demonstrator's script, 12 s reach + 4 s settle + 4 strokes of 10 s + 2 s hold
play_duration: 74.0  # s: a play run
stroke_window: [16.0, 71.3]  # s: a stroke counts when its middle lies here; 71.3 = 16 + 4 x 1.25 x 11.06 s
min_strokes: 4
tolerance:  # of the demonstrations' mean figures (1)
  period: 0.25
  interval: 0.25  # start to start, rests at the turns included
  length: 0.25
contact:
  percentile: 10  # of the training demonstrations' stroke contact, one share a demonstration (%)
stroke_hysteresis: 0.02  # m: a reversal of the pad's travel shorter than this is jitter, not a turn
stroke_smoothing: 0.2  # s: the travel is smoothed over this before its turns are found
contact_force: 0.5  # N: above this the pad touches the desk
safe_force: 60.0  # N: above this, an excess-force event
fallback:  # only where a run's demonstrations cannot be read, and labelled so
  source: "the demo's 15 demonstrations (bcil demo, seed 0: docs/demo-report)"
  period: 11.06  # s
  interval: 10.33  # s
  length: 0.195  # m
  contact: 0.873  # their 10th percentile
  first_stroke: [12.8, 18.3]  # s
strict:  # the pass mark before version 2
  play_duration: 58.0
  stroke_window: [16.0, 56.0]
  min_strokes: 4
  tolerance:
    period: 0.25
    interval: null
    length: 0.25
  contact:
    share: 0.9
