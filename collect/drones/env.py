"""MAQC: multi-quadcopter flocking and leader-following on PyBullet, behind the TeamEnv contract.

    import ma2cl
    env = ma2cl.make_env("drones/flock", obs="kin", act="pid", agents=4)   # options: DronesOptions
    step = env.reset(seed=0)                 # step.obs: [4, 12] float32
    step = env.step(np.zeros((4, 3)))        # pid actions: target offsets of 0.1 m * a

Actions per agent, in [-1, 1] (values outside are clipped; NaN/inf or a wrong shape is an error):
  rpm (4-d): motor j turns at hover_rpm * (1 + 0.05 a_j).
  pid (3-d): target position = current position + 0.1 m * a, tracked by the cascaded PID.
  vel (3-d): target velocity = 0.25 m/s * a (the original's speed limit, 3% of 30 km/h),
             tracked by the same PID with the position error held at zero.
Observations per agent:
  kin: [12] float32 in [-1, 1]: position (x, y / 15 m, z / 5 m, z clipped to [0, 5] so in [0, 1]),
       roll, pitch, yaw / pi, linear velocity / 3 m/s (all three axes), world-frame angular
       velocity / 10 rad/s; each clipped to the range first.
  rgb: [48, 64, 4] uint8 from the onboard camera: RGB plus depth (255 = 5 m or more) or alpha.
Global state: [12 N] float32, the kin vectors of all drones in order.
Labels (float32, world frame, SI units): position, velocity, attitude (rpy), angular_velocity
[N, 3]; teammates_rel_position [N, N-1, 3]: row i holds x_j - x_i for j = 0..N-1 without i.
"""

from __future__ import annotations

import numpy as np

from ma2cl.collect.drones import tasks
from ma2cl.collect.drones import vehicle as v
from ma2cl.collect.drones.control import ATTITUDE_GAIN_SCALE, CascadedPID
from ma2cl.collect.drones.options import DronesOptions, ids
from ma2cl.collect.drones.sim import IMAGE_H, IMAGE_W, PHYSICS_MODELS, DroneWorld
from ma2cl.core.config import to_dict
from ma2cl.core.env import TeamEnv, TeamSpec, TeamStep
from ma2cl.core.errors import UserError

DEFAULT_EPISODE_SECONDS = 5.0
RPM_ACTION_SCALE = 0.05
PID_ACTION_SCALE = 0.1
"""m per unit of a pid action."""
SPEED_LIMIT = 0.03 * v.MAX_SPEED_KMH / 3.6
"""m/s per unit of a vel action (0.25 m/s)."""
OBS_SCALE = np.array([15.0, 15.0, 5.0, np.pi, np.pi, np.pi, 3.0, 3.0, 3.0, 10.0, 10.0, 10.0])
OBS_LOW = -OBS_SCALE.copy()
OBS_LOW[2] = 0.0
OBS_SIZE = 12
_FLOAT32 = np.dtype(np.float32)
_LABEL_COLUMNS = tuple((slice(None), slice(a, a + 3)) for a in (0, 6, 3, 9))
"""Indices of position, velocity, attitude, angular velocity in the [N, 12] state (premade: a
slice built per step costs about as much as the indexing)."""
RANDOM_INIT_MIN_SEPARATION = 0.25
"""m between any two drones' random start positions."""


def _choice(name: str, value, allowed) -> None:
    if value not in allowed:
        raise UserError(f"--{name.replace('_', '-')} {value!r}: expected one of {', '.join(map(str, allowed))}")


def check_config(cfg: DronesOptions) -> str:
    """Validate the drone options; return the task name."""
    task = cfg.env.split("/", 1)[1] if cfg.env.startswith("drones/") else ""
    if task not in tasks.TASKS:
        raise UserError(f"unknown environment id '{cfg.env}': expected one of {', '.join(ids())}")
    _choice("obs", cfg.obs, ("kin", "rgb"))
    _choice("act", cfg.act, ("rpm", "pid", "vel"))
    _choice("reward", cfg.reward, tasks.REWARDS)
    _choice("rgb_fourth", cfg.rgb_fourth, ("depth", "alpha"))
    _choice("physics_model", cfg.physics_model, PHYSICS_MODELS)
    if not isinstance(cfg.agents, int) or cfg.agents < 2:
        raise UserError(f"--agents {cfg.agents}: expected an integer >= 2 (the tasks need a leader and a follower)")
    if cfg.episode_steps < 0:
        raise UserError(f"--episode-steps {cfg.episode_steps}: expected >= 0 (0 = 5 s at the control rate)")
    if cfg.control_hz <= 0 or cfg.physics_hz <= 0 or cfg.physics_hz % cfg.control_hz:
        raise UserError(
            f"--physics-hz {cfg.physics_hz} / --control-hz {cfg.control_hz}: expected positive "
            f"rates with physics_hz a multiple of control_hz (e.g. 240 / 48)"
        )
    if cfg.frame_every < 1:
        raise UserError(f"--frame-every {cfg.frame_every}: expected >= 1")
    return task


def attitude_gain_scale(physics_model: str) -> np.ndarray | float:
    """The PID's attitude gain scale for a physics model: the published gains (1.0) for the original,
    whose cylinder inertia they were tuned on; for ours scaled by real / cylinder inertia
    (control.ATTITUDE_GAIN_SCALE), which gives the same closed loop."""
    return 1.0 if physics_model == "original" else ATTITUDE_GAIN_SCALE


OBS_INV_SCALE = (1.0 / OBS_SCALE).astype(np.float32)
OBS_LOW_NORMALISED = (OBS_LOW / OBS_SCALE).astype(np.float32)


def _full(x, n: int, dtype=np.float64) -> np.ndarray:
    """A constant repeated to [n, len(x)]: elementwise NumPy on tiny arrays is about twice as fast
    without broadcasting, which matters at thousands of steps per second."""
    x = np.atleast_1d(np.asarray(x, dtype=dtype))
    return np.ascontiguousarray(np.broadcast_to(x, (n, x.shape[0])))


def _random_positions(rng: np.random.Generator, n: int) -> np.ndarray:
    """[N, 3] start positions: xy uniform in a square around the origin, z in [0.1125, 1] m, any two
    drones at least 0.25 m apart (rejection sampling, drone by drone)."""
    half = max(1.0, 0.25 * np.sqrt(n))
    out = np.empty((n, 3))
    for i in range(n):
        for _ in range(1000):
            cand = np.array([rng.uniform(-half, half), rng.uniform(-half, half), rng.uniform(v.START_Z, 1.0)])
            if i == 0 or np.min(np.linalg.norm(out[:i] - cand, axis=1)) >= RANDOM_INIT_MIN_SEPARATION:
                break
        out[i] = cand
    return out


class DroneTeamEnv(TeamEnv):
    """N drones, one task, one PyBullet client. See the module docstring for spaces and labels."""

    def __init__(self, cfg: DronesOptions):
        self.task = check_config(cfg)
        self.cfg = cfg
        n = cfg.agents
        self.n = n
        self.max_steps = cfg.episode_steps or int(round(DEFAULT_EPISODE_SECONDS * cfg.control_hz))
        self.world = DroneWorld(
            n, cfg.physics_hz, cfg.control_hz, cfg.ground_effect, cfg.drag, cfg.downwash, cfg.physics_model
        )
        # rpm actions with kin observations need rotation matrices only for videos: computed on demand
        self.world.keep_rot = cfg.act != "rpm" or cfg.obs == "rgb" or self.world.effects
        self.pid = CascadedPID(n, 1.0 / cfg.control_hz, attitude_gain_scale(cfg.physics_model))
        act_size = 4 if cfg.act == "rpm" else 3
        obs_shape = (OBS_SIZE,) if cfg.obs == "kin" else (IMAGE_H, IMAGE_W, 4)
        options = to_dict(cfg)
        options["episode_steps"] = self.max_steps
        self.spec = TeamSpec(
            env_id=cfg.env,
            n_agents=n,
            obs_kind="state" if cfg.obs == "kin" else "image",
            obs_shape=obs_shape,
            obs_dtype="float32" if cfg.obs == "kin" else "uint8",
            obs_valid_size=(int(np.prod(obs_shape)),) * n,
            act_kind="continuous",
            act_size=act_size,
            act_valid_size=(act_size,) * n,
            global_state_size=OBS_SIZE * n,
            labels={
                "position": (n, 3),
                "velocity": (n, 3),
                "attitude": (n, 3),
                "angular_velocity": (n, 3),
                "teammates_rel_position": (n, n - 1, 3),
            },
            control_hz=float(cfg.control_hz),
            max_steps=self.max_steps,
            options=options,
            label_agent_axis={
                "position": 0,
                "velocity": 0,
                "attitude": 0,
                "angular_velocity": 0,
                "teammates_rel_position": 0,
            },
        )
        self.images = np.zeros((n, IMAGE_H, IMAGE_W, 4), dtype=np.uint8) if cfg.obs == "rgb" else None
        self.rewards = tasks.RewardFunction(self.task, cfg.reward, n)
        self._obs_scale = _full(OBS_INV_SCALE, n, np.float32)
        self._obs_lo, self._obs_hi = _full(OBS_LOW_NORMALISED, n, np.float32), _full(np.ones(OBS_SIZE), n, np.float32)
        self._act_scale = _full(
            {"rpm": RPM_ACTION_SCALE * v.HOVER_RPM, "pid": PID_ACTION_SCALE, "vel": SPEED_LIMIT}[cfg.act], n
        )[:, :1].repeat(act_size, axis=1)
        self._hover = _full(np.full(4, v.HOVER_RPM), n)
        self._rpm_scale = RPM_ACTION_SCALE * v.HOVER_RPM
        self._rpm_lists = cfg.act == "rpm" and not self.world.effects
        """Step rpm actions as plain floats: the same rpm as action_to_rpm (hover + scale a, the same
        float operations), without its NumPy calls, whose fixed cost is most of it at a few drones."""
        self._pid_lists = cfg.act == "pid" and not self.world.effects
        """Step pid actions on plain floats: target = pos + 0.1 a from the world's state lists into
        the PID's ``rpm_flat`` (the same float operations as action_to_rpm's)."""
        self._act_shape = (n, act_size)
        # teammates_rel_position = x_j - x_i from one gather of the [N, 12] float32 state: [2, N, N-1, 3]
        # flat indices of x_j and of x_i per (i, k-th teammate j, axis)
        self._rel_index = np.array(
            [
                [
                    [[(j if which == 0 else i) * OBS_SIZE + axis for axis in range(3)] for j in range(n) if j != i]
                    for i in range(n)
                ]
                for which in (0, 1)
            ]
        )
        self.rng = np.random.default_rng(0)
        self.t = 0

    # contract ----------------------------------------------------------------------------------
    def _reset(self, seed: int | None) -> TeamStep:
        """Start an episode. ``seed`` reseeds the start-position generator (used with random_init);
        ``None`` continues it (it starts from seed 0, so runs are reproducible)."""
        if seed is not None:
            self.rng = np.random.default_rng(seed)
        start = _random_positions(self.rng, self.n) if self.cfg.random_init else v.start_positions(self.n)
        self.world.place(start)
        self.pid.reset()
        self.t = 0
        return self._observe(0.0, np.zeros(self.n), truncated=False)

    def _step(self, actions: np.ndarray) -> TeamStep:
        """actions: [N, 4] (rpm) or [N, 3] (pid, vel) in [-1, 1]."""
        w = self.world
        if self._rpm_lists:  # rpm actions, base model: rpm and wrench on plain floats (no NumPy calls)
            scale, hover = self._rpm_scale, v.HOVER_RPM
            w.step([[x * scale + hover for x in row] for row in self._action_rows(actions)])
        elif self._pid_lists:  # the PID on the world's state lists
            scale, kin, rot = PID_ACTION_SCALE, w.kin_list, w.rot_rows
            assert rot is not None  # the world keeps the matrices for pid actions (keep_rot)
            target = [
                [kin[12 * i + k] + x * scale for k, x in enumerate(row)]
                for i, row in enumerate(self._action_rows(actions))
            ]
            w.step(self.pid.rpm_flat(kin, 12, rot, target))
        else:
            w.step(self.action_to_rpm(self.check_actions(actions), rows=True))  # float32 [N, A] in [-1, 1]
        self.t += 1
        r, team = self.rewards.of_flat(w.kin_list, 12)
        return self._observe(team, r, self.t >= self.max_steps)

    def _action_rows(self, actions) -> list[list[float]]:
        """check_actions(actions).tolist() (the same values and errors), without its NumPy calls
        when the actions are a float array of the right shape already within [-1, 1]: what the
        plain-float paths take."""
        if type(actions) is np.ndarray and actions.shape == self._act_shape:
            rows = (actions if actions.dtype is _FLOAT32 else actions.astype(np.float32)).tolist()
            for row in rows:
                for x in row:
                    if not -1.0 <= x <= 1.0:  # out of range or NaN: clipped or refused there
                        return self.check_actions(actions).tolist()
            return rows
        return self.check_actions(actions).tolist()

    def _render(self) -> np.ndarray:
        """The chase view: [240, 320, 3] uint8."""
        return self.world.chase_image()

    def _close(self) -> None:
        self.world.close()

    # internals -------------------------------------------------------------------------------
    def action_to_rpm(self, a: np.ndarray, rows: bool = False) -> np.ndarray | list[list[float]]:
        """Clipped actions [N, A] -> motor speeds [N, 4] (runs the PID for pid/vel); ``rows``: as N
        lists of 4 floats (DroneWorld.step takes either; the PID makes lists)."""
        w = self.world
        scaled = a * self._act_scale  # rpm offsets, position offsets (m) or velocities (m/s)
        if self.cfg.act == "rpm":
            return (scaled + self._hover).tolist() if rows else scaled + self._hover
        pid = self.pid.rpm_rows if rows else self.pid.rpm
        pos, rpy = w.pos, w.rpy
        if self.cfg.act == "pid":
            return pid(pos, w.rot, rpy, w.vel, pos + scaled)
        return pid(pos, w.rot, rpy, w.vel, pos, target_vel=scaled, target_yaw=rpy[:, 2])

    def _observe(self, reward: float, agent_rewards: np.ndarray, truncated: bool) -> TeamStep:
        w = self.world
        # one conversion (float64 -> float32 per value, as astype); the labels are views of it
        raw = np.array(w.kin_list, dtype=np.float32).reshape(self.n, OBS_SIZE)
        kin = raw * self._obs_scale
        np.maximum(kin, self._obs_lo, out=kin)
        np.minimum(kin, self._obs_hi, out=kin)
        if self.images is None:
            obs = kin
        else:
            if self.t % self.cfg.frame_every == 0:
                w.onboard_images(self.images, self.cfg.rgb_fourth)
            obs = self.images.copy()
        pos, vel, rpy, ang_vel = _LABEL_COLUMNS
        mates = raw.take(self._rel_index)  # [x_j | x_i] per (i, k-th teammate j, axis)
        labels = {
            "position": raw[pos],
            "velocity": raw[vel],
            "attitude": raw[rpy],
            "angular_velocity": raw[ang_vel],
            "teammates_rel_position": np.subtract(mates[0], mates[1]),
        }
        return TeamStep(
            obs, kin.reshape(-1), labels, reward, False, truncated, {"agent_rewards": agent_rewards, "t": self.t}
        )


def make(cfg: DronesOptions) -> DroneTeamEnv:
    """Build ``cfg.env`` (registered in ``ma2cl.collect.registry`` for the drones/... ids)."""
    return DroneTeamEnv(cfg)
