# Variance-based adaptation, Eq. (1) (ours): beta = 1 where the original ProMP's min std <= eps.
name: variance
learn: true
gate:
  _target_: torchrl_residual.transforms.VarianceGate
  eps: 0.002                # metres; default demos: min std <= 2 mm from step 39 of 80 (5 mm also opens at 5-15)
