# @package _global_
# Our soft rows in the paper-scale ED case (experiment=paper_ed safety=soft). With a disturbance the
# size of the control, a robust row asks a pair to hold about disturbance * ||g||_1 / decay beyond
# the margin, and at decay 0.5 that is more than goals 0.51 apart leave: the layer held agents back
# near their goals and cost 5-7 training-reward points. Decay 0.75, chosen on seeds 31-32 (which no
# table uses): the reward of no layer, 0 new collisions (docs/RESULTS.md, "Our rows' ED reward").
safety:
  decay: 0.75
