# @package _global_
# The default learner: the paper's SAC (TorchRL's SACLoss) with the directional term
# weight * ||tanh(loc(s)) - a*(s)||^2 in the actor loss (training.sac.SACDirectionalLearner), its exploration
# bounded to a small fixed entropy weight. Schema and checks: training.config.SACDirectionalConfig.
defaults:
  - /agent/sac@agent
  - _self_

agent:
  name: sac_directional
  weight: 1000.0            # lambda: the term dominates the actor's loss (the critic's action gradient is noise here)
  lr: 1.0e-3                # Adam: actor, critics
  alpha_init: 0.001         # the entropy weight, fixed: a learned one grows ~75x in a run and widens the std
  fixed_alpha: true
  init_scale: 0.1           # the policy's initial std (before the tanh), as the directional learner's noise
  init_random_frames: 0     # the policy acts from the first frame (its mean starts at the zero residual)
  updates_per_frame: 0.25   # one SAC update per 4 frames (1,500 a run): the success of one per frame, a
                            # quarter of the learning time (docs/learners.md)
  target:
    reference: interest_goal
    follow_nominal: [z]     # axes aimed at the nominal pose instead: z keeps the demonstrations' descent timing
    lead: estimate          # d: steps between a set-point change and the error it answers | an integer
    gain: 1.0
    response: estimate      # r(d) per axis, fitted to the learner's episodes (training/response.py) | 6 numbers
    max_gain: 10.0          # G = L / r(d) at most this per axis
    keep_episodes: 60
    interest_offset: from_reward  # fit the interest object's unobserved offset (a grasp error) to the rewards | none

residual:
  obs_position_scale: [0.002, 0.002, 0.01]
