# The task spec of the demo's and evaluate's --quick runs (kinova_bcil.tasks.spec.TaskSpec): their demonstrator
# makes one 5 s stroke after a 4 s reach and 2 s of settling, so a run is 13 s and one stroke counts.
version: "2-quick"
task: mopping
demonstration_duration: 13.0  # s: 4 s reach + 2 s settle + 1 stroke of 5 s + 2 s hold
play_duration: 13.0
stroke_window: [6.0, 11.0]
min_strokes: 1
tolerance:
  period: 0.25
  interval: 0.25
  length: 0.25
contact:
  percentile: 10
stroke_hysteresis: 0.02
stroke_smoothing: 0.2
contact_force: 0.5
safe_force: 60.0
fallback:
  source: "the quick demo's 2 demonstrations (bcil demo --quick, seed 0)"
  period: 6.34
  interval: null  # one stroke each
  length: 0.176
  contact: 0.096
  first_stroke: [5.4, 6.0]
strict:
  play_duration: 13.0
  stroke_window: [6.0, 11.0]
  min_strokes: 1
  tolerance:
    period: 0.25
    interval: null
    length: 0.25
  contact:
    share: 0.9
