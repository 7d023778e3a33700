# Hard MADDPG: project onto the linearized safe set (Eq. 3); infeasible -> clipped raw action.
strategy: hard
margin: 0.33
