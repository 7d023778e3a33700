# @package _global_
# Our hard rows in the paper-scale ED case (experiment=paper_ed safety=hard): decay 0.5 instead of
# the preset's 0.3, for the reason conf/specialized/paper_ed_soft.yaml gives. On seeds 31-32, which
# no table uses: 0.3 cost 15.1 and 17.0 training-reward points against no layer, 0.5 cost 5.7 and
# 7.2 with 0.4% infeasible episodes, 1.0 cost 1.7 and 3.3 but left 22-24% of episodes infeasible;
# 0 new collisions at every decay (docs/RESULTS.md, "Our rows' ED reward").
safety:
  decay: 0.5
