# A test scenario, not the paper's: Section 5.2's Chua circuits at dt = 0.02, disturbed from t = 1 s and
# compensated from 3 s (the paper: 30 s and 45 s), within 1e-2 by t = 16 s.
version: 1
name: quick_chua
description: Quick test variant of the Chua consensus (Section 5.2)
graph: graphs/fig1.yaml
time:
  dt: 0.02
  t_final: 22.0
controller:
  gamma: 3.0          # Theorem 1 needs gamma > max_i (1 + M_i) / h_i = 2
  regulator: true
initial:
  seed: 7
  range: [-5.0, 5.0]
convergence:
  tolerance: 1.0e-2
# f_i = y^2 / 2, d_i^0 = y_i(0): the outputs reach the average of the initial outputs.
# Agent i is disturbed at frequency 4 - i from t = 1 s; the observers compensate from 3 s.
# Agent 4 would get frequency 0, which is unobservable (the paper's mistake): it is undisturbed.
agents:
  - id: 1
    plant: {type: chua}
    cost: {type: quadratic, a: 0.5}
    resource: initial_output
    sensor: {disturbance: {start: 1.0, terms: [{amplitude: 2.0, frequency: 3.0, phase: 0.4}]}}
    observer: {compensate_from: 3.0}
  - id: 2
    plant: {type: chua}
    cost: {type: quadratic, a: 0.5}
    resource: initial_output
    sensor: {disturbance: {start: 1.0, terms: [{amplitude: 1.5, frequency: 2.0, phase: 1.1}]}}
    observer: {compensate_from: 3.0}
  - id: 3
    plant: {type: chua}
    cost: {type: quadratic, a: 0.5}
    resource: initial_output
    sensor: {disturbance: {start: 1.0, terms: [{amplitude: 1.0, frequency: 1.0, phase: -0.7}]}}
    observer: {compensate_from: 3.0}
  - id: 4
    plant: {type: chua}
    cost: {type: quadratic, a: 0.5}
    resource: initial_output
