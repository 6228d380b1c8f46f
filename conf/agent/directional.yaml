# The directional residual learner (torchrl_residual.training.directional): a feedback policy regressed onto
# the directional targets of the last episodes. Schema and checks: training.config.DirectionalConfig.
name: directional
hidden: [128, 128]
lr: 1.0e-3                  # Adam
updates_per_episode: 200
batch_size: 256
noise: 0.1                  # std of the exploration noise on the residual in [-1, 1]
target:
  reference: nominal        # nominal | goal: the pose the end-effector's error is taken to
  lead: 3                   # d: steps between a set-point change and the error it answers
  gain_pos: 0.5             # L: set-point metres per metre of position error
  gain_rot: 0.5             # L: set-point radians per radian of orientation error
  keep_episodes: 20
