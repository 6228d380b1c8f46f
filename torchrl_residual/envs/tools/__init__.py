"""Command-line tools on the simulated task: the nominal-only check and the episode video.

* ``python -m torchrl_residual.envs.tools.nominal_check``: the paper's nominal-only baseline (Sec. IV-B);
* ``python -m torchrl_residual.envs.tools.video``: an episode's MP4 and its snapshot strip.
"""
