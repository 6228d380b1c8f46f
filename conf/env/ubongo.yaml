# The simulated Ubongo insertion (torchrl_residual.envs.make_env) on one task of the family
# (torchrl_residual.envs.scene.tasks.TASKS: screw | screw_mirrored | bar | tight; its scene, start region and
# demonstrations); `config` goes over the task's UbongoEnvConfig, missing keys keep their defaults (low gains,
# reward w_p = 100, w_q = 50, 100 steps, 5 mm / 5 degrees).
name: ubongo
task: screw
config:
  gains: low
video:
  height: 240
  width: 320
