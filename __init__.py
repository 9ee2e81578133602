"""ma2cl: representation pretraining for multi-agent reinforcement learning.

The repository root is this package. Its stage folders are subpackages:
``ma2cl.collect`` (environments, behaviour policies, collector), ``ma2cl.datasets`` (the on-disk
format, readers, samplers, exports), ``ma2cl.pretrain`` (encoders, objectives, probes) and
``ma2cl.finetune`` (online MAPPO / MAT). ``ma2cl.core`` holds what every job shares: configs,
run directories, the command line. ``ma2cl.make_env(id, **options)`` builds any registered
environment; ``ma2cl.env_ids()`` lists them.
"""

__version__ = "0.1.0"


def make_env(env: str, **options):
    """Build an environment (a ``ma2cl.core.env.TeamEnv``) by id, gym-style::

        env = ma2cl.make_env("drones/flock", obs="kin", act="rpm", agents=4)
        step = env.reset(seed=0)                         # step.obs: [4, 12] float32

    The keyword options are those of the id's family (``DronesOptions``, ``MamujocoOptions``, ...),
    checked as on the command line: an unknown option, one of another family or a value outside
    its choices is a ``UserError`` naming it."""
    from ma2cl.collect.registry import make_env as _make_env

    return _make_env(env, **options)


def env_ids() -> list[str]:
    """Every registered environment id (``drones/flock``, ``mamujoco/HalfCheetah-6x1``, ...)."""
    from ma2cl.collect.registry import env_ids as _env_ids

    return _env_ids()
