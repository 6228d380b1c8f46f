# @package _global_
# Physics-free PoseLagEnv (torchrl_residual.testing) with synthetic demonstrations: smoke tests of the loop.
env:
  name: toy
  config:
    horizon: 20
    lag: 0.5
    goal_tolerance: 0.01
  video: null
eval:
  new_starts: 0             # smoke tests: no measurement on new starts (eval.new_starts=40 asks for one)
