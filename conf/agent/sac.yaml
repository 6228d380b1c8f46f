# SAC as in the paper (Sec. IV-A), TorchRL SACLoss; schema and checks: torchrl_residual.training.config.SACConfig.
name: sac
hidden: [128, 128]          # actor and critics: 2 x 128 ReLU
gamma: 0.99
tau: 0.005                  # Polyak factor of the target critics
alpha_init: 1.0             # learned entropy weight, initial value
fixed_alpha: false          # true: alpha stays alpha_init
lr: 3.0e-4                  # Adam: actor, critics and entropy weight
batch_size: 100
buffer_size: 20000         # replay capacity; total_frames must fit (every transition of a run is kept)
init_random_frames: 100     # uniform random residuals before the first update
updates_per_frame: 1.0
init_scale: 1.0             # initial policy std (before the tanh)
init_weight: 1.0e-3         # last actor layer ~ U(-w, w), zero bias: initial residual mean ~ 0
target_entropy: auto        # auto = -6 (minus the action dimension) or a number
compile: false              # torch.compile the SACLoss forward (18-53 s once, then an update in ~0.6 of the time)
