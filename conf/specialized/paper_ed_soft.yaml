# @package _global_
# Our soft rows in the paper-scale ED case (experiment=paper_ed safety=soft). With a disturbance the
# size of the control, a robust row asks a pair to keep about disturbance * ||g||_1 / decay beyond
# the margin before it may approach freely, and at decay 0.5 that holds agents back near goals 0.51
# apart: 5-7 training-reward points below no layer. Decay 1.0 (the paper's one-step rows, with our
# drift, robust rows and reserve), chosen on seeds 31-32, which no table uses: within 1.0 point of no
# layer on each (uniform goals), 0 new collisions; 0.75 cost 2.4 and 5.0 (goals 0.51 apart);
# docs/RESULTS.md, "Our rows' ED reward".
safety:
  decay: 1.0
