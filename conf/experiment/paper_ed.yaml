# @package _global_
# The paper's exogenous-disturbance case study at paper scale (8000 episodes).
experiment: paper_ed
episodes: 8000
env:
  init: safe
  disturbance: 1.0
