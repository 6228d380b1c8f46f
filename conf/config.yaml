# Residual SAC on the object-centric ProMP nominal (paper Sec. III-E, IV-A).
#   python train.py adaptation=variance seed=0
#   python train.py -m adaptation=nominal,always,variance,distance seed=0,1,2,3,4
# Every key is checked once at start-up (torchrl_residual.training.config.validate_config).
defaults:
  - adaptation: variance   # nominal | always | variance | distance | time | delayed
  - env: ubongo            # ubongo (MuJoCo Panda) | toy (physics-free PoseLagEnv, for smoke tests)
  - agent: sac
  - logger: wandb          # wandb (offline by default) | csv | none
  - _self_

seed: 0
total_frames: 6000          # policy steps of one trial; 100 steps per episode -> about 60 episodes
resume: false               # continue from <run dir>/checkpoint.pt (pass hydra.run.dir=<that run's dir>)
demos: null                 # null: the shipped default set (torchrl_residual.demos.DEFAULT_DEMOS); else a path
device: cpu
num_threads: 1              # torch.set_num_threads
progress: true              # tqdm progress bar

promp:
  num_basis: 10             # paper Sec. IV-A; "auto" = ProMP.select_num_basis over num_basis_candidates
  num_basis_candidates: [4, 6, 8, 10, 12, 15, 20]

residual:                   # the residual stack (torchrl_residual.transforms), paper Sec. III-D to III-F
  max_delta_pos: 0.015      # metres, residual position range per axis (tanh-squashed to it)
  max_delta_rot: 0.122      # radians (7 degrees), per axis-angle coordinate
  nominal_steps: 80         # policy steps over which the ProMP phase runs 0 -> 1
  cond_std: 0.001           # metres, std of the conditioning on the observed start
  include_phase: true       # observation = ee_pose (7) + phase (1)
  extra_obs_poses: []       # 7-D poses appended to the observation: nominal_pose and/or env_action (the last command)
  rate: null                # null: the paper's residual; a number: the action moves a held residual by at most this (IntegratedResidual)
  pose_delta: false         # append the end-effector's motion over the last step (PoseDelta, 6) to the observation
  delta_scale: 0.001        # ... seen in units of 1 mm / 1 mrad
  hold_steps: 1             # the agent decides its residual every k policy steps and holds it (1 = 10 Hz)
  obs_position_scale: 0.01  # the agent sees (ee_pose - ee goal pose) / scale: positions in cm (or [sx, sy, sz]) ...
  obs_orientation_scale: 0.01  # ... and quaternion components in units of ~1.15 degrees (lateral and angles of
                               # order 1, z from about 17 to 0; [0.03,0.03,0.1] / 0.05 give unit-order inputs)

collector:
  frames_per_batch: 50      # frames collected between update phases
  init_random_frames: 100   # uniform random residuals before the first update (paper: 100)
  utd_ratio: 1.0            # updates per collected frame

eval:
  every_frames: 500         # evaluate the deterministic policy every N frames (and at 0 and at the end)
  episodes: 10              # fixed start poses, the same for every strategy and seed
  seed: 1000                # seed of the eval env; independent of `seed`
  video: true               # MP4 of the final policy on the first eval start

checkpoint:
  every_frames: 2000        # atomic checkpoint.pt in the run dir; 0 disables
  keep_replay: true         # store the replay buffer contents in the checkpoint

hydra:
  run:
    dir: outputs/${now:%Y-%m-%d}/${now:%H-%M-%S}_${adaptation.name}_seed${seed}
  sweep:
    dir: multirun/${now:%Y-%m-%d}/${now:%H-%M-%S}
    subdir: ${adaptation.name}_seed${seed}
  job:
    chdir: false
