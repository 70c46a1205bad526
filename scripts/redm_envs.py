"""Parameterised gymnasium environments used by redm for ground-truth evaluation.

redm embeds this file in its binary and registers these ids with gymnasium; it is also importable
from Python (``import redm_envs`` with ``scripts/`` on ``sys.path``) so that analysis scripts build
exactly the same environments.

Ids and their parameter (paper Section 4.1 / 4.3):

* ``redm/InvertedPendulum-v5``     ``gravity_scale``: gravity = scale x the model's default (-9.81)
* ``redm/MountainCarContinuous-v0`` ``coef``: the 3 in ``v += 0.0015 a - 0.0025 cos(coef x)``
* ``redm/AcrobotContinuous-v1``    ``dt``: RK4 step of a continuous-torque (Box[-1, 1]) Acrobot
* ``redm/HalfCheetah-v5``, ``redm/Hopper-v5``, ``redm/Walker2d-v5``  ``gravity_scale``

At the default parameter each one reproduces the stock environment step for step
(``tests/bridge.rs`` checks it).
"""

import math

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.envs.classic_control.acrobot import AcrobotEnv, bound, rk4, wrap
from gymnasium.envs.classic_control.continuous_mountain_car import Continuous_MountainCarEnv
from gymnasium.envs.mujoco.half_cheetah_v5 import HalfCheetahEnv
from gymnasium.envs.mujoco.hopper_v5 import HopperEnv
from gymnasium.envs.mujoco.inverted_pendulum_v5 import InvertedPendulumEnv
from gymnasium.envs.mujoco.walker2d_v5 import Walker2dEnv


class ContinuousAcrobotEnv(AcrobotEnv):
    """Acrobot-v1 with a continuous torque in [-1, 1] and a settable RK4 step ``dt``.

    With torque in {-1, 0, 1} and dt = 0.2 it is the stock Acrobot-v1 step for step.
    """

    def __init__(self, dt: float = 0.2, render_mode=None):
        super().__init__(render_mode=render_mode)
        self.dt = float(dt)
        self.action_space = spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32)

    def step(self, a):
        s = self.state
        assert s is not None, "Call reset before using ContinuousAcrobotEnv."
        torque = float(np.clip(np.asarray(a, dtype=np.float64).reshape(-1)[0], -1.0, 1.0))
        if self.torque_noise_max > 0:
            torque += self.np_random.uniform(-self.torque_noise_max, self.torque_noise_max)
        ns = rk4(self._dsdt, np.append(s, torque), [0, self.dt])
        ns[0] = wrap(ns[0], -math.pi, math.pi)
        ns[1] = wrap(ns[1], -math.pi, math.pi)
        ns[2] = bound(ns[2], -self.MAX_VEL_1, self.MAX_VEL_1)
        ns[3] = bound(ns[3], -self.MAX_VEL_2, self.MAX_VEL_2)
        self.state = ns
        terminated = self._terminal()
        reward = -1.0 if not terminated else 0.0
        return self._get_ob(), reward, terminated, False, {}


class CoefMountainCarEnv(Continuous_MountainCarEnv):
    """MountainCarContinuous-v0 whose hill is ``cos(coef * x)`` (stock: coef = 3)."""

    def __init__(self, coef: float = 3.0, render_mode=None, goal_velocity=0):
        super().__init__(render_mode=render_mode, goal_velocity=goal_velocity)
        self.coef = float(coef)

    def step(self, action):
        position = self.state[0]
        velocity = self.state[1]
        force = min(max(action[0], self.min_action), self.max_action)
        velocity += force * self.power - 0.0025 * math.cos(self.coef * position)
        velocity = min(max(velocity, -self.max_speed), self.max_speed)
        position += velocity
        position = min(max(position, self.min_position), self.max_position)
        if position == self.min_position and velocity < 0:
            velocity = 0
        terminated = bool(position >= self.goal_position and velocity >= self.goal_velocity)
        reward = 100.0 if terminated else 0.0
        reward -= math.pow(action[0], 2) * 0.1
        self.state = np.array([position, velocity], dtype=np.float32)
        return self.state, reward, terminated, False, {}


def _scaled_gravity(cls):
    """A constructor for MuJoCo env ``cls`` whose gravity is ``gravity_scale`` x its default."""

    def make(gravity_scale: float = 1.0, **kwargs):
        env = cls(**kwargs)
        env.model.opt.gravity[:] = env.model.opt.gravity * float(gravity_scale)
        env.gravity_scale = float(gravity_scale)
        return env

    make.__name__ = f"{cls.__name__}_scaled_gravity"
    return make


# id -> (entry point, max_episode_steps, stock id)
VARIANTS = {
    "redm/InvertedPendulum-v5": (_scaled_gravity(InvertedPendulumEnv), 1000, "InvertedPendulum-v5"),
    "redm/MountainCarContinuous-v0": (CoefMountainCarEnv, 999, "MountainCarContinuous-v0"),
    "redm/AcrobotContinuous-v1": (ContinuousAcrobotEnv, 500, "Acrobot-v1"),
    "redm/HalfCheetah-v5": (_scaled_gravity(HalfCheetahEnv), 1000, "HalfCheetah-v5"),
    "redm/Hopper-v5": (_scaled_gravity(HopperEnv), 1000, "Hopper-v5"),
    "redm/Walker2d-v5": (_scaled_gravity(Walker2dEnv), 1000, "Walker2d-v5"),
}


def register_all():
    """Registers every variant with gymnasium (idempotent)."""
    for env_id, (entry_point, max_steps, _) in VARIANTS.items():
        if env_id not in gym.registry:
            gym.register(id=env_id, entry_point=entry_point, max_episode_steps=max_steps)


def make(env_id: str, **kwargs):
    """``gym.make`` for a redm variant id (registers on first use)."""
    register_all()
    return gym.make(env_id, **kwargs)


def step(env, action):
    """One step, flattened for the Rust bridge: (obs, reward, terminated, truncated, info)."""
    obs, reward, terminated, truncated, info = env.step(action)
    return obs, float(reward), bool(terminated), bool(truncated), info


register_all()
