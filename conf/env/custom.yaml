# @package _global_
# Your own TorchRL env (training.config.EnvSelection; docs/examples/residual_pendulum.py does it end to end):
#   python train.py env=custom env.make._target_=my_pkg.make_env env.nominal._target_=my_pkg.make_nominal \
#       env.max_steps=200 adaptation=delayed
# `make` is called without arguments and seeded; `nominal` returns a TensorDictModule writing `nominal_key`,
# which ResidualAction composes as a = alpha a_nom + beta residual_scale a_res. The variance gate reads the
# ProMP (the Panda's); distance needs a pose key; always, time, delayed and nominal work on any env.
defaults:
  - override /agent: sac   # the directional term needs the Panda's poses: a custom env learns with SAC

env:
  name: custom
  config: {}
  make:
    _target_: ???           # a factory returning the base TorchRL env
  nominal:
    _target_: ???           # a factory returning the nominal TensorDictModule
  nominal_key: nominal_action
  residual_scale: 1.0       # s: the residual's range, a number or one per action dimension
  policy_obs_keys: null     # keys concatenated into the agent's observation; null: the env's own vectors
  max_steps: null           # the episode length in policy steps (a StepCounter truncates)
  video: null
