# SAC (paper Sec. IV-A): 2 x 128 ReLU actor and critics, learned alpha, Adam 3e-4, gamma 0.99, batch 100.
hidden: [128, 128]
actor_hidden: null          # null: the actor uses `hidden` (the paper's); [] = linear actor (a saturated P-law + bias)
gamma: 0.99
tau: 0.005                  # Polyak factor of the target critics
alpha_init: 1.0
lr_actor: 3.0e-4
lr_critic: 3.0e-4
lr_alpha: 3.0e-4
loss_function: l2
batch_size: 100
buffer_size: null          # null: keeps every transition of the run (total_frames)
init_scale: 1.0             # initial policy std (before tanh)
scale_lb: 1.0e-4
init_weight: 1.0e-3         # last actor layer ~ U(-w, w), zero bias: initial residual mean ~ 0
reward_scale: 1.0           # multiplies the stored reward (critic targets); logged returns are unscaled
critic_burn_in: 0           # frames before the actor and alpha are updated (critics only until then)
target_entropy: auto        # "auto" = -6 (TorchRL: minus the action dimension) or a number
critic_layer_norm: false    # LayerNorm after each hidden layer of the Q networks (RLPD, Ball et al. 2023)
gated_only: false           # store only transitions where the gate lets the residual act (beta > 0)
n_steps: 1                  # n-step TD targets (TorchRL MultiStep over each collected batch); 1 = the paper's TD(0)
noise_correlation: 0.0      # AR(1) correlation of the collector's exploration noise (0 = SAC's white noise)
state_dependent_noise: false  # the AR(1) noise drives an affine map of the observation (gSDE, Raffin et al. 2021)
actor_ema: 0.0              # > 0: evaluate (and deploy) a Polyak average of the actor's weights with this factor
critic: mlp                 # mlp (the paper's) | dueling: Q = V(s) + A(s, a) - A(s, 0)
actor_eps: 1.0e-8           # Adam epsilon of the actor (torch's default); larger: small gradients give small steps
privileged_critic: false    # the critics also see the simulator's privileged_state (asymmetric actor-critic)
ensemble: sac               # sac (the paper's clipped double Q) | redq: REDQLoss, actor on the mean of the critics
num_qvalue_nets: 2          # critics (the paper: 2; REDQ: 10)
sub_sample_len: 2           # redq: critics whose minimum forms the TD target at each update
potential_shaping: 0.0      # k > 0: shaped replay rewards, potential k r(s) / (1 - gamma) (Ng et al. 1999); logs stay unshaped
action_penalty: 0.0         # c > 0: stored reward minus c ||a||^2 on the residual in [-1, 1]^6
