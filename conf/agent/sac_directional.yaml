# @package _global_
# The paper's SAC with the directional term weight * ||tanh(loc(s)) - a*(s)||^2 in the actor loss
# (training.sac.SACDirectionalLearner). Schema and checks: training.config.SACDirectionalConfig.
defaults:
  - /agent/sac@agent
  - _self_

agent:
  name: sac_directional
  weight: 10.0              # lambda
  target:
    reference: interest_goal
    lead: 5
    gain: 1.0
    response: [0.24, 0.57, 0.49, 0.1, 0.17, 0.17]
    keep_episodes: 60
    interest_offset: from_reward  # fit the interest object's unobserved offset (a grasp error) to the rewards | none

residual:
  obs_position_scale: [0.002, 0.002, 0.01]
