# Residual learning on the object-centric ProMP nominal (paper Sec. III-E, IV-A).
#   python train.py adaptation=variance seed=0
#   python train.py -m adaptation=nominal,always,variance,distance seed=0,1,2,3,4
# Types, defaults and ranges: torchrl_residual.training.config (TrainConfig), checked once at start-up.
defaults:
  - train_schema
  - _self_                 # first: a group option may set keys of this file (agent=directional does)
  - adaptation: variance   # nominal | always | variance | distance | time | delayed
  - agent: sac_directional # sac_directional (SAC steered by the directional term) | sac (the paper's) | directional
  - env: ubongo            # ubongo (MuJoCo Panda) | toy (physics-free PoseLagEnv, for smoke tests) | custom (yours)
  - logger: wandb          # wandb (offline by default) | csv | none

seed: 0
total_frames: 6000          # policy steps of one trial; 100 steps per episode -> 60 episodes
resume: false               # continue from <run dir>/checkpoint.pt (pass hydra.run.dir=<that run's dir>)
demos: null                 # null: the shipped default set (torchrl_residual.demos.DEFAULT_DEMOS); else a path
num_threads: 1              # torch.set_num_threads
device: cpu                 # networks, losses, replay and updates: cpu | cuda | cuda:N | mps (MuJoCo stays on the CPU)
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
  obs_position_scale: [0.01, 0.01, 0.01]  # the agent sees (ee_pose - ee goal pose) / scale: x, y, z in cm ...
  obs_orientation_scale: 0.01  # ... and quaternion components in units of about 1.15 degrees

collector:
  frames_per_batch: 50      # frames collected between learning phases

eval:
  every_frames: 500         # evaluate the deterministic policy every N frames (and at 0 and at the end)
  episodes: 10              # fixed start poses, the same for every strategy and seed
  seed: 1000                # seed of the eval env; independent of `seed`
  new_starts: 40            # the final policy on this many new starts, drawn from new_seed (0: none)
  new_seed: 7000            # never a tuning seed: the starts measure, they are not looked at to tune
  video: true               # MP4 of the final policy on the first eval start
  batch: 10                 # episodes run at once (env=ubongo: a SerialEnv under the transforms; 1: one by one)
  background: true          # env=ubongo on the CPU: evaluate in a worker process beside the training (false: here)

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
  job_logging:
    loggers:
      absl: {level: WARNING}     # dm_control's import-time INFO lines (MuJoCo version, GL backend)
      torchrl: {level: WARNING}  # storage and collector set-up lines
  help:
    app_name: train.py
    template: |-
      python train.py [group=option ...] [key=value ...]: residual learning on the ProMP nominal (paper Sec. IV).

      == Groups ==
      $APP_CONFIG_GROUPS
      == Examples ==
      python train.py adaptation=variance seed=1        the paper's variance-based adaptation
      python train.py adaptation=nominal                 the nominal alone, same evaluation
      python train.py env=toy total_frames=300           physics-free toy env: a quick check of the loop
      python train.py resume=true hydra.run.dir=DIR      continue a run with its own config
      python train.py resume=true hydra.run.dir=DIR total_frames=8000   extend a run
      python train.py -m adaptation=always,variance,distance seed=0,1,2,3,4

      Every key and its value: python train.py --cfg job
      Types, defaults and ranges: torchrl_residual/training/config.py (TrainConfig, SACConfig)
      Hydra's own options: python train.py --hydra-help
