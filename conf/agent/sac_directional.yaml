# The paper's SAC with the directional term weight * ||tanh(loc(s)) - a*(s)||^2 in the actor loss
# (training.sac.SACDirectionalLearner). Schema and checks: training.config.SACDirectionalConfig.
defaults:
  - sac
  - _self_

name: sac_directional
weight: 10.0                # lambda
target:
  reference: nominal
  lead: 3
  gain_pos: 0.5
  gain_rot: 0.5
  keep_episodes: 20
