# A test scenario, not the paper's: Section 5.1's inventories with gamma = 3 and dt = 0.05, made to
# converge to 1e-4 by t = 20 s (the paper's needs 96 s for 1e-6), so that realtime tests take seconds.
version: 1
name: quick_inventory
description: Quick test variant of the inventory control (Section 5.1), the same y* = (4.57, 2.41, 1.69, 1.33)
graph: graphs/fig1.yaml
time:
  dt: 0.05
  t_final: 25.0
controller:
  gamma: 3.0          # Corollary 1: any gamma > 0 (the inventories are exponentially passive)
  regulator: true     # false: the baseline of Yi et al. 2016, which ends at (5.53, 2.37, 1.32, 0.79)
initial:
  seed: 1
  range: [0.0, 6.0]
convergence:
  tolerance: 1.0e-4
agents:   # f_i = 0.1 i I^2 - 0.05 i I + i, theta_i = D_i = I_i^r = i
  - {id: 1, plant: {type: inventory, theta: 1.0, demand: 1.0}, cost: {type: quadratic, a: 0.1, b: -0.05, c: 1.0}, resource: 1.0}
  - {id: 2, plant: {type: inventory, theta: 2.0, demand: 2.0}, cost: {type: quadratic, a: 0.2, b: -0.10, c: 2.0}, resource: 2.0}
  - {id: 3, plant: {type: inventory, theta: 3.0, demand: 3.0}, cost: {type: quadratic, a: 0.3, b: -0.15, c: 3.0}, resource: 3.0}
  - {id: 4, plant: {type: inventory, theta: 4.0, demand: 4.0}, cost: {type: quadratic, a: 0.4, b: -0.20, c: 4.0}, resource: 4.0}
