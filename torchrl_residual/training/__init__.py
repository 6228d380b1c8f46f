"""Training of the residual policy (paper Sec. III-C, IV-A): typed config, learners, replay, evaluation, loop.

``train(cfg, run_dir)`` is what ``python train.py`` runs; the pieces are usable on their own:
:func:`validate_config` / :class:`TrainConfig`, :func:`make_learner` and :class:`SACLearner`,
:func:`make_replay_buffer`, :func:`evaluate`, :func:`save_checkpoint` / :func:`load_checkpoint`.
"""

from .checkpoint import load_checkpoint, save_checkpoint
from .config import SACConfig, TrainConfig
from .evaluation import EVAL_KEYS, evaluate, zero_residual_policy
from .learners import Learner, make_learner
from .loop import train
from .replay import make_replay_buffer
from .sac import SACLearner, make_loss, make_sac_modules
from .validation import UsageError, validate_config

__all__ = [
    "TrainConfig",
    "SACConfig",
    "validate_config",
    "UsageError",
    "Learner",
    "make_learner",
    "SACLearner",
    "make_sac_modules",
    "make_loss",
    "make_replay_buffer",
    "evaluate",
    "zero_residual_policy",
    "save_checkpoint",
    "load_checkpoint",
    "train",
    "EVAL_KEYS",
]
