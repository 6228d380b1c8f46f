# @package _global_
# The directional residual learner (torchrl_residual.training.directional): a feedback policy regressed onto
# the directional targets of the last episodes. Schema and checks: training.config.DirectionalConfig.
agent:
  name: directional
  hidden: [128, 128]
  lr: 1.0e-3                # Adam
  updates_per_episode: 50    # Adam steps after each episode (200 before: docs/learners.md)
  batch_size: 256
  noise: 0.1                # std of the exploration noise on the residual in [-1, 1]
  average: 0.3              # the evaluated policy's weights move this far towards each refit
  target:
    reference: interest_goal  # interest_goal | ee_goal | ee_nominal: whose error, to what
    follow_nominal: [z]       # axes aimed at the nominal pose instead of the reference (z: the descent) | []
    lead: estimate          # d: steps between a set-point change and the error it answers | an integer
    gain: 1.0               # L: G = L / response, a full Newton step through the measured response
    response: estimate      # r(d) per axis, fitted to the learner's episodes (training/response.py) | 6 numbers
    max_gain: 10.0          # G = L / r(d) at most this per axis
    keep_episodes: 60
    interest_offset: from_reward  # fit the interest object's unobserved offset (a grasp error) to the rewards | none

# the lateral position in units of 2 mm: a few-mm lateral offset decides the insertion, and in cm it is an
# input difference the policy does not resolve
residual:
  obs_position_scale: [0.002, 0.002, 0.01]
