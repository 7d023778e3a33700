# @package _global_
# The paper's unsafe-initialization case study at paper scale (8000 episodes).
experiment: paper_ui
episodes: 8000
collection: episodes  # the authors' blocks: every env reset at each block's start, one episode each, 8000 exactly
env:
  goal_separation: 0.51  # the authors' scenario resamples goals until every pair is 0.51 apart
  init: unsafe
  disturbance: 0.0
safety:
  margin: 0.35
