# Unconstrained MADDPG: no safety layer.
strategy: none
