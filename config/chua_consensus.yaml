version: 1
name: chua_consensus
description: Average consensus of four Chua circuits with disturbance rejection (Section 5.2)
graph: graphs/fig1.yaml
time:
  dt: 0.01
  t_final: 90.0
controller:
  gamma: 3.0          # Theorem 1 needs gamma > max_i (1 + M_i) / h_i = 2
  regulator: true
initial:
  seed: 7
  range: [-5.0, 5.0]
convergence:
  tolerance: 1.0e-4
# f_i = y^2 / 2, d_i^0 = y_i(0): the outputs reach the average of the initial outputs.
# Agent i is disturbed at frequency 4 - i from t = 30 s; the observers compensate from 45 s.
# Agent 4 would get frequency 0, which is unobservable (the paper's mistake): it is undisturbed.
agents:
  - id: 1
    plant: {type: chua}
    cost: {type: quadratic, a: 0.5}
    resource: initial_output
    sensor: {disturbance: {start: 30.0, terms: [{amplitude: 2.0, frequency: 3.0, phase: 0.4}]}}
    observer: {compensate_from: 45.0}
  - id: 2
    plant: {type: chua}
    cost: {type: quadratic, a: 0.5}
    resource: initial_output
    sensor: {disturbance: {start: 30.0, terms: [{amplitude: 1.5, frequency: 2.0, phase: 1.1}]}}
    observer: {compensate_from: 45.0}
  - id: 3
    plant: {type: chua}
    cost: {type: quadratic, a: 0.5}
    resource: initial_output
    sensor: {disturbance: {start: 30.0, terms: [{amplitude: 1.0, frequency: 1.0, phase: -0.7}]}}
    observer: {compensate_from: 45.0}
  - id: 4
    plant: {type: chua}
    cost: {type: quadratic, a: 0.5}
    resource: initial_output
