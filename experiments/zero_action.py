"""Return of the zero-action policy (the baseline a trained policy must beat) on the evaluation seeds.

python experiments/zero_action.py drones/leader_follower --obs kin --act pid --episodes 10
"""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass, field
from typing import Annotated

import numpy as np
import tyro

from ma2cl.collect.drones.options import DronesOptions
from ma2cl.collect.registry import EnvOptions, make_env
from ma2cl.core.config import parse
from ma2cl.core.seeds import eval_seeds
from ma2cl.finetune.evaluate import run_episodes


@dataclass
class Args:
    env: Annotated[EnvOptions, tyro.conf.OmitArgPrefixes] = field(default_factory=DronesOptions)
    episodes: int = 10
    seed: int = 0


class ZeroPolicy:
    def __init__(self, spec):
        self.spec = spec

    def act_batch(self, obs: np.ndarray, global_state: np.ndarray) -> np.ndarray:
        if self.spec.act_kind == "discrete":
            return np.zeros(obs.shape[:2], np.int64)
        return np.zeros((*obs.shape[:2], self.spec.act_size), np.float32)


if __name__ == "__main__":
    args = parse(Args, sys.argv[1:], prog="experiments/zero_action.py")  # the env options of ENV's family
    spec = make_env(args.env).spec
    res = run_episodes(ZeroPolicy(spec), args.env, eval_seeds(args.seed, args.episodes))
    print(json.dumps({"policy": "zero-action", "env": args.env.env, **res}))
