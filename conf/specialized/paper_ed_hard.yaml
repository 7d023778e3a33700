# @package _global_
# Our hard rows in the paper-scale ED case (experiment=paper_ed safety=hard): decay 0.5 instead of
# the preset's 0.3, for the reason conf/specialized/paper_ed_soft.yaml gives. Chosen on seeds 31-32
# (which no table uses): 0 new collisions, 0.4% infeasible episodes, the reward within 3 points of
# no layer where 0.3 cost 12; decay 1.0 gained 4 more but left 22-24% of episodes infeasible
# (docs/RESULTS.md, "Our rows' ED reward").
safety:
  decay: 0.5
