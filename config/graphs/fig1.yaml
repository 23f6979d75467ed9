# The communication graph of Fig. 1 of Tang & Yi: 1-2, 2-3, 2-4, 3-4, unit weights.
description: Fig. 1 of the paper
edges:
  - [1, 2]
  - [2, 3]
  - [2, 4]
  - [3, 4]
