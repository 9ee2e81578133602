"""The smallest fine-tuning budget the fine-tuning tests share: 2 updates of 2 environments x 8 steps, no
evaluation, no checkpoint before the end, no worker processes, small networks. Tests name the environment, the
output directory and what they vary on top (``pythonpath = ["tests"]`` in pyproject.toml makes it importable)."""

from __future__ import annotations

TINY_FINETUNE = dict(
    steps=32,
    envs=2,
    rollout=8,
    epochs=1,
    minibatches=2,
    aux_batch=8,
    eval_every=0,
    eval_episodes=1,
    checkpoint_every=10**9,
    workers=0,
    tensorboard=False,
    progress=False,
    embed_dim=16,
    hidden=16,
)
