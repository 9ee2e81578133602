"""Environment speed next to a bare simulator loop: ``ma2cl bench env``.

    ma2cl bench env drones/flock --obs kin --act rpm --agents 4 --steps 2000 --json

The environment is stepped with zero actions (drones: hover rpm, or hold position under the PID)
so that it runs the same physics as the family's bare loop (``BARE_LOOPS``: for drones the same
bodies, forces and stepping at hover rpm with no environment logic; for MaMuJoCo Gymnasium-Robotics'
own ``parallel_env``). Episode resets are included in the environment's time. The two loops run
interleaved in the same process, ``--block`` steps of one, then ``--block`` steps of the other,
each clocked on its own: both see the same machine at every moment, so the ratio holds steady
where a shared machine's speed drifts by tens of percent within a minute. Each of ``--repeats``
measurements times ``--steps`` steps of each loop; rates and the ratio env / bare are the medians
over the repeats.
"""

from __future__ import annotations

import dataclasses
import json
import statistics
import time
from collections.abc import Callable
from typing import Annotated, Protocol

import numpy as np
import pybullet as p
import tyro

from ma2cl.collect.drones.options import DronesOptions
from ma2cl.collect.registry import EnvOptions, make_env
from ma2cl.core.errors import UserError


@dataclasses.dataclass
class EnvBenchConfig:
    """Environment steps/s next to a bare simulator loop."""

    env: Annotated[EnvOptions, tyro.conf.OmitArgPrefixes] = dataclasses.field(default_factory=DronesOptions)
    """Environment and its options (stepped with zero actions)."""
    steps: int = 2000
    """Timed environment steps per repeat (the bare loop runs as many)."""
    seed: int = 0
    """Reset seed of the first episode (later episodes use seed + k)."""
    repeats: int = 3
    """Measurements of ``steps`` steps of each loop; the medians are reported."""
    block: int = 25
    """Steps of one loop before switching to the other."""
    cpu_time: bool = False
    """Measure this process's CPU time instead of wall time (steadier on a shared machine)."""
    json: bool = False
    """Print one JSON object instead of a readable line."""


class Loop(Protocol):
    """What the interleaved timer runs: ``run(steps)`` advances the loop, ``close()`` frees it."""

    def run(self, steps: int) -> None: ...

    def close(self) -> None: ...


class EnvLoop:
    """``make_env(cfg)`` stepped with zero actions, resetting (seed + k) when an episode ends."""

    def __init__(self, cfg: EnvOptions, seed: int):
        self.env = make_env(cfg)
        spec = self.env.spec
        shape = (spec.n_agents,) if spec.act_kind == "discrete" else (spec.n_agents, spec.act_size)
        self.actions = np.zeros(shape, dtype=np.int64 if spec.act_kind == "discrete" else np.float32)
        self.seed, self.episode = seed, 0
        self.env.reset(seed)

    def run(self, steps: int) -> None:
        env, actions = self.env, self.actions
        for _ in range(steps):
            step = env.step(actions)
            if step.terminated or step.truncated:
                self.episode += 1
                env.reset(self.seed + self.episode)

    def close(self) -> None:
        self.env.close()


class DronesBareLoop:
    """A bare PyBullet loop over the environment's own world: per physics step the same force calls
    per drone as the world's step at hover rpm (two, the hover wrench; with ``--physics-model
    original`` its five per-link calls) and ``stepSimulation``; per control step the drones' states
    read as PyBullet returns them; for rgb the same camera images at the same rate. No controller,
    NumPy state, observations, labels or rewards. Deterministic (``seed`` is accepted for the
    common interface only)."""

    def __init__(self, cfg: EnvOptions, seed: int = 0):
        from ma2cl.collect.drones import vehicle as v
        from ma2cl.collect.drones.env import DroneTeamEnv
        from ma2cl.collect.drones.sim import IMAGE_H, IMAGE_W, _link_calls

        env = make_env(cfg)  # checks the options and builds the world the environment steps
        assert isinstance(env, DroneTeamEnv)
        self.env, options = env, env.spec.options
        self.rgb = options["obs"] == "rgb"
        self.frame_every, self.rgb_fourth = options["frame_every"], options["rgb_fourth"]
        world = self.world = env.world
        n = world.n
        world.place(v.start_positions(n))
        # the hover wrench as the environment's step computes it (exactly zero torque without effects)
        rows = world.wrench(np.full((n, 4), v.HOVER_RPM)).tolist()
        self.calls = [(body, r[:3], r[3:]) for body, r in zip(world.ids, rows)]
        self.link_calls = _link_calls(world.ids, [[v.HOVER_RPM] * 4] * n) if world.original else None
        """The original model's per-link calls at hover rpm (as its step makes them), else None."""
        self.images = np.zeros((n, IMAGE_H, IMAGE_W, 4), dtype=np.uint8)
        self.t = 0

    def run(self, steps: int) -> None:
        """``steps`` control steps."""
        from ma2cl.collect.drones.sim import BODY_TORQUE_FLAG

        # the same (body, force, torque) list and bound PyBullet functions as DroneWorld.step, so that
        # the two loops differ by the environment's own work only (module attribute lookups in
        # the inner loop cost the bare loop about 7% at 8 drones)
        world, calls = self.world, self.calls
        apply_force, apply_torque, step_simulation = p.applyExternalForce, p.applyExternalTorque, p.stepSimulation
        get_pose, get_vel, frame = p.getBasePositionAndOrientation, p.getBaseVelocity, p.LINK_FRAME
        c, zero, bodies, substeps = world.cid, [0.0, 0.0, 0.0], world.ids, world.substeps
        for t in range(self.t, self.t + steps):
            if self.link_calls is not None:
                self._physics_original()
            else:
                for _ in range(substeps):
                    for body, force, torque in calls:
                        apply_force(body, -1, force, zero, frame, physicsClientId=c)
                        apply_torque(body, -1, torque, BODY_TORQUE_FLAG, physicsClientId=c)
                    step_simulation(physicsClientId=c)
            for body in bodies:
                get_pose(body, physicsClientId=c)
                get_vel(body, physicsClientId=c)
            if self.rgb and t % self.frame_every == 0:
                world.read_state()
                world.onboard_images(self.images, self.rgb_fourth)
        self.t += steps

    def _physics_original(self) -> None:
        """One control step's physics steps of the original model at hover rpm: the same calls and
        loop as ``DroneWorld._step_original`` without effects."""
        from ma2cl.collect.drones import vehicle as v

        world, calls = self.world, self.link_calls
        assert calls is not None
        apply_force, apply_torque, step_simulation = p.applyExternalForce, p.applyExternalTorque, p.stepSimulation
        c, zero, frame = world.cid, [0.0, 0.0, 0.0], p.LINK_FRAME
        (l0, l1, l2, l3), com = v.PROP_LINKS, v.COM_LINK
        for _ in range(world.substeps):
            for body, f0, f1, f2, f3, torque in calls:
                apply_force(body, l0, f0, zero, frame, physicsClientId=c)
                apply_force(body, l1, f1, zero, frame, physicsClientId=c)
                apply_force(body, l2, f2, zero, frame, physicsClientId=c)
                apply_force(body, l3, f3, zero, frame, physicsClientId=c)
                apply_torque(body, com, torque, frame, physicsClientId=c)
            step_simulation(physicsClientId=c)

    def close(self) -> None:
        self.env.close()


class MaMuJoCoBareLoop:
    """A raw Gymnasium-Robotics ``parallel_env`` loop with random actions (or all actions held at
    0 with ``zero_actions``, to match a loop that steps the adapter so), resetting when an episode
    ends."""

    ACTION_CYCLE = 1000
    """Random actions are drawn up front for this many steps and reused in turn."""

    def __init__(self, cfg: EnvOptions, seed: int = 0, zero_actions: bool = True):
        from ma2cl.collect.mamujoco.env import make_parallel_env
        from ma2cl.collect.mamujoco.layouts import parse_id
        from ma2cl.collect.mamujoco.options import MamujocoOptions

        assert isinstance(cfg, MamujocoOptions)
        self.env = make_parallel_env(parse_id(cfg.env), cfg.agent_obsk)
        rng = np.random.default_rng(seed)
        agents = self.env.possible_agents
        spaces = {a: self.env.action_space(a) for a in agents}
        size = {a: (self.ACTION_CYCLE,) + spaces[a].shape for a in agents}
        actions = {
            a: np.zeros(size[a], spaces[a].dtype)
            if zero_actions
            else rng.uniform(spaces[a].low, spaces[a].high, size=size[a])
            for a in agents
        }
        self.actions = [{a: actions[a][t] for a in agents} for t in range(self.ACTION_CYCLE)]
        self.env.reset(seed=seed)
        self.t = 0

    def run(self, steps: int) -> None:
        env, actions, cycle = self.env, self.actions, self.ACTION_CYCLE
        for t in range(self.t, self.t + steps):
            _, _, terminations, truncations, _ = env.step(actions[t % cycle])
            if any(terminations.values()) or any(truncations.values()):
                env.reset()
        self.t += steps

    def close(self) -> None:
        self.env.close()


BARE_LOOPS: dict[str, Callable[[EnvOptions, int], Loop]] = {"drones": DronesBareLoop, "mamujoco": MaMuJoCoBareLoop}
"""Environment family (the id before "/") -> its bare loop ``(cfg, seed)``, stepped with zero actions."""


def bare_steps_per_s(
    cfg: EnvOptions, steps: int, seed: int, cpu_time: bool = False, zero_actions: bool = False
) -> float:
    """Steps/s of ``MaMuJoCoBareLoop`` run alone for ``steps`` steps (resets included). ``cpu_time``
    measures this process's CPU time instead of wall time (steadier on a shared machine)."""
    clock = time.process_time if cpu_time else time.perf_counter
    loop = MaMuJoCoBareLoop(cfg, seed, zero_actions)
    try:
        start = clock()
        loop.run(steps)
        return steps / (clock() - start)
    finally:
        loop.close()


def interleaved_rates(a: Loop, b: Loop, steps: int, block: int, clock: Callable[[], float]) -> tuple[float, float]:
    """Steps/s of loops ``a`` and ``b``, run alternately ``block`` steps at a time until each has
    run ``steps``, each timed on its own."""
    time_a = time_b = 0.0
    done = 0
    while done < steps:
        k = min(block, steps - done)
        t0 = clock()
        a.run(k)
        t1 = clock()
        b.run(k)
        t2 = clock()
        time_a += t1 - t0
        time_b += t2 - t1
        done += k
    return steps / time_a, steps / time_b


def bench_env(cfg: EnvBenchConfig) -> dict:
    """Measure and print; returns {env, steps_per_s, bare_steps_per_s, ratio, ...}."""
    if cfg.steps < 1 or cfg.repeats < 1 or cfg.block < 1:
        raise UserError(
            f"--steps {cfg.steps} / --repeats {cfg.repeats} / --block {cfg.block}: expected positive integers"
        )
    env_loop = EnvLoop(cfg.env, cfg.seed)  # validates the id and the options
    family = cfg.env.env.split("/", 1)[0]
    if family not in BARE_LOOPS:
        env_loop.close()
        raise UserError(
            f"environment family '{family}' of '{cfg.env.env}' has no bare loop to compare with "
            f"(expected one of {', '.join(BARE_LOOPS)})"
        )
    clock = time.process_time if cfg.cpu_time else time.perf_counter
    bare_loop = BARE_LOOPS[family](cfg.env, cfg.seed)
    try:
        env_loop.run(5)  # warm caches outside the timed loops
        bare_loop.run(5)
        rates = [interleaved_rates(env_loop, bare_loop, cfg.steps, cfg.block, clock) for _ in range(cfg.repeats)]
    finally:
        env_loop.close()
        bare_loop.close()
    return _report(cfg, rates)


def _report(cfg: EnvBenchConfig, rates: list[tuple[float, float]]) -> dict:
    """The result of ``bench_env`` from the per-repeat (env, bare) rates; printed as JSON or a line."""
    env_rates, bare_rates = [e for e, _ in rates], [b for _, b in rates]
    steps_per_s, bare = statistics.median(env_rates), statistics.median(bare_rates)
    result = {
        "env": cfg.env.env,
        **{k: getattr(cfg.env, k, None) for k in ("obs", "act", "agents")},  # (drones options)
        "steps": cfg.steps,
        "repeats": cfg.repeats,
        "block": cfg.block,
        "clock": "cpu" if cfg.cpu_time else "wall",
        "steps_per_s": round(steps_per_s, 1),
        "bare_steps_per_s": round(bare, 1),
        "ratio": round(statistics.median(e / b for e, b in rates), 3),
        "env_rates": [round(e, 1) for e in env_rates],
        "bare_rates": [round(b, 1) for b in bare_rates],
    }
    if cfg.json:
        print(json.dumps(result))
    else:
        print(
            f"{cfg.env.env}: {steps_per_s:.0f} steps/s, bare loop {bare:.0f} steps/s, "
            f"ratio {result['ratio']:.2f} (median of {cfg.repeats} x {cfg.steps} steps interleaved "
            f"every {cfg.block}, {'CPU' if cfg.cpu_time else 'wall'} time)"
        )
    return result
