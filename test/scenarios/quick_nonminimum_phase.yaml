# A test scenario, not the paper's: Section 5.3's agents at dt = 0.02, disturbed from t = 2 s and
# compensated from 5 s (the paper: 75 s and 95 s), within 0.1 by t = 16 s (cubic zero dynamics: slow).
version: 1
name: quick_nonminimum_phase
description: Quick test variant of the non-minimum-phase agents (Section 5.3)
graph: graphs/fig1.yaml
time:
  dt: 0.02
  t_final: 22.0
controller:
  gamma: 2.0
  regulator: true
initial:
  seed: 3
  range: [-1.0, 1.0]
convergence:
  tolerance: 1.0e-1   # cubic zero dynamics: slow, not exponential convergence
# Disturbance at frequency 4 - i from t = 2 s (agents 1-3), compensation from 5 s,
# with the paper's observer gains L_1..L_3. The paper's L_4 = (5, 5, 5) for frequency 0
# leaves S - L D with eigenvalues (0, 0, -10): agent 4 is undisturbed here.
agents:
  - id: 1
    plant: {type: nonminimum_phase}
    cost: {type: expression, expr: "(y + 3)**2"}
    resource: 1.0
    sensor: {disturbance: {start: 2.0, terms: [{amplitude: 1.0, frequency: 3.0, phase: 0.2}]}}
    observer: {gain: [5.00, 6.72, 2.19], compensate_from: 5.0}
  - id: 2
    plant: {type: nonminimum_phase}
    cost: {type: expression, expr: "y**2 * log(1 + y**2) + (y + 1)**2"}
    resource: 2.0
    sensor: {disturbance: {start: 2.0, terms: [{amplitude: 1.0, frequency: 2.0, phase: 0.9}]}}
    observer: {gain: [5.00, 6.51, 2.75], compensate_from: 5.0}
  - id: 3
    plant: {type: nonminimum_phase}
    cost: {type: expression, expr: "log(exp(-0.1 * y) + exp(0.3 * y)) + y**2"}
    resource: 3.0
    sensor: {disturbance: {start: 2.0, terms: [{amplitude: 1.0, frequency: 1.0, phase: -0.5}]}}
    observer: {gain: [5.00, 6.07, 3.69], compensate_from: 5.0}
  - id: 4
    plant: {type: nonminimum_phase}
    cost: {type: expression, expr: "y**2 / (25 * sqrt(y**2 + 1)) + (y - 3)**2"}
    resource: 4.0
