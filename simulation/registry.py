"""Every environment the project serves, one ``EnvSpec`` each, made the same way everywhere.

The paper's ten environments are built in. Users add their own without editing the project:

- ``--env my_pkg.module:MyEnv`` on any command, where ``MyEnv`` is a ``gymnasium`` MuJoCo
  environment class (a ``MujocoEnv`` subclass): it is registered on first use, with exact restore
  of its MuJoCo state, as the built-in MuJoCo environments are;
- or an entry point in the group ``multi_feedback_rlhf.environments`` of their own package, whose
  object is an ``EnvSpec`` (or a function returning one or several), looked up when an id is not
  known yet.
"""

from __future__ import annotations

import importlib
import importlib.metadata
import threading
import warnings
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym

from protocol import Backend

ENTRY_POINT_GROUP = "multi_feedback_rlhf.environments"
"""Where other packages' entry points register their environments."""
DEFAULT_GOAL = "Judge the behaviour by the environment's own goal."


class UnknownEnvironment(ValueError):
    """An environment id the project does not know and cannot register."""


@dataclass(frozen=True)
class EnvSpec:
    """The facts of one environment.

    Attributes:
        env_id: the id every message and command uses.
        backend: how its simulator saves and restores exact state.
        gym_id: what ``gymnasium.make`` is called with (default: ``env_id``).
        make_kwargs: further ``gymnasium.make`` arguments (Meta-World's task name, say).
        registers: a module whose import registers ``gym_id`` with gymnasium.
        goal: what good behaviour is, in words a person judges by (the environment's own reward,
            paraphrased): shown on every labelling page.
        success_key: the ``info`` key of its success metric, if it has one (reported beside returns).
    """

    env_id: str
    backend: Backend
    gym_id: str | None = None
    make_kwargs: Mapping[str, Any] = field(default_factory=dict)
    registers: str | None = None
    goal: str = DEFAULT_GOAL
    success_key: str | None = None


def _mujoco(env_id: str, goal: str) -> EnvSpec:
    return EnvSpec(env_id, Backend.MUJOCO, goal=goal)


def _highway(env_id: str, goal: str) -> EnvSpec:
    return EnvSpec(env_id, Backend.HIGHWAY, registers="highway_env", goal=goal)


_BUILT_IN = (
    _mujoco("HalfCheetah-v5",
            "Run forward (to the right in the clip) as fast as possible; large joint efforts cost a little."),
    _mujoco("Walker2d-v5", "Walk forward (to the right in the clip) as fast as possible without falling."),
    _mujoco("Swimmer-v5", "Swim forward (to the right in the clip) as fast as possible."),
    _mujoco("Ant-v5", "Walk forward (along the x axis) as fast as possible, staying upright and healthy."),
    _mujoco("Hopper-v5", "Hop forward (to the right in the clip) as fast as possible without falling."),
    _mujoco("Humanoid-v5", "Walk forward as fast as possible without falling."),
    _highway("merge-v0", "Drive fast on the highway, make room for the cars merging in, and never crash."),
    _highway("highway-fast-v0", "Drive fast, keep to the right-hand lanes where you can, and never crash."),
    _highway("roundabout-v0", "Go through the roundabout quickly, keep to your lane, and never crash."),
    EnvSpec("sweep-into-v3", Backend.METAWORLD, gym_id="Meta-World/MT1", make_kwargs={"env_name": "sweep-into-v3"},
            registers="metaworld", goal="Sweep the puck into the hole with the robot arm.", success_key="success"),
)  # fmt: skip

MUJOCO_ENV_IDS = tuple(s.env_id for s in _BUILT_IN if s.backend is Backend.MUJOCO)
HIGHWAY_ENV_IDS = tuple(s.env_id for s in _BUILT_IN if s.backend is Backend.HIGHWAY)
METAWORLD_ENV_IDS = tuple(s.env_id for s in _BUILT_IN if s.backend is Backend.METAWORLD)
ENV_IDS = tuple(s.env_id for s in _BUILT_IN)
"""The paper's ten environments (Meta-World by its task name)."""

_REGISTRY: dict[str, EnvSpec] = {s.env_id: s for s in _BUILT_IN}
_LOCK = threading.Lock()
_ENTRY_POINTS_READ = False


def register(spec: EnvSpec) -> None:
    """Add an environment (``ValueError`` if another one has its id)."""
    with _LOCK:
        known = _REGISTRY.get(spec.env_id)
        if known is not None and known != spec:
            raise ValueError(f"environment {spec.env_id!r} is registered already, differently")
        _REGISTRY[spec.env_id] = spec


def spec_of(env_id: str) -> EnvSpec:
    """The environment's facts, registering it first if it comes from an entry point or is given as
    ``module:Class``.

    Raises:
        UnknownEnvironment: in one line, with the known ids.
    """
    found = _REGISTRY.get(env_id)
    if found is not None:
        return found
    _read_entry_points()
    if env_id not in _REGISTRY and ":" in env_id:
        register(_from_class(env_id))
    found = _REGISTRY.get(env_id)
    if found is None:
        raise UnknownEnvironment(
            f"unknown environment {env_id!r}; known: {', '.join(_REGISTRY)}; or give a MuJoCo environment class "
            "as module:Class"
        )
    return found


def _read_entry_points() -> None:
    global _ENTRY_POINTS_READ
    if _ENTRY_POINTS_READ:
        return
    _ENTRY_POINTS_READ = True
    for entry_point in importlib.metadata.entry_points(group=ENTRY_POINT_GROUP):
        loaded = entry_point.load()
        specs = loaded() if callable(loaded) and not isinstance(loaded, EnvSpec) else loaded
        for spec in [specs] if isinstance(specs, EnvSpec) else list(_specs(specs, entry_point.name)):
            register(spec)


def _specs(found: object, name: str) -> Iterable[EnvSpec]:
    if not isinstance(found, Iterable) or not all(isinstance(s, EnvSpec) for s in found):
        raise UnknownEnvironment(f"entry point {name!r} of {ENTRY_POINT_GROUP} gives no EnvSpec")
    return found


def _from_class(env_id: str) -> EnvSpec:
    """``module:Class`` of a MuJoCo environment as a registered spec (its class is its gym entry point)."""
    module_name, _, class_name = env_id.partition(":")
    try:
        module = importlib.import_module(module_name)
    except ImportError as error:
        raise UnknownEnvironment(f"environment {env_id!r}: cannot import {module_name!r} ({error})") from None
    cls = getattr(module, class_name, None)
    from gymnasium.envs.mujoco.mujoco_env import MujocoEnv

    if not (isinstance(cls, type) and issubclass(cls, MujocoEnv)):
        raise UnknownEnvironment(
            f"environment {env_id!r}: {class_name!r} in {module_name} is not a gymnasium MujocoEnv class "
            "(only MuJoCo environments can be served from module:Class)"
        )
    gym_id = f"rlhf-custom/{module_name}.{class_name}-v0"
    if gym_id not in gym.registry:
        gym.register(id=gym_id, entry_point=cls, max_episode_steps=getattr(cls, "max_episode_steps", 1000))  # type: ignore[arg-type]
    goal = (cls.__doc__ or "").strip().split("\n\n")[0].replace("\n", " ") or DEFAULT_GOAL
    return EnvSpec(env_id, Backend.MUJOCO, gym_id=gym_id, goal=goal)


def make_env(env_id: str, seed: int | None = None, render_size: int | None = None) -> gym.Env[Any, Any]:
    """Make an environment the project knows (see ``spec_of``).

    Args:
        seed: Meta-World's task-list seed (the other envs are seeded at reset).
        render_size: with it, ``env.render()`` returns ``rgb_array`` frames of this height (and
            width, but for highway-env, whose frames have their own fixed size). MuJoCo renders
            offscreen through ``MUJOCO_GL`` (``egl`` works without a display or GPU).

    Raises:
        UnknownEnvironment: an id it does not know.
    """
    spec = spec_of(env_id)
    if spec.registers is not None:
        importlib.import_module(spec.registers)  # registers its ids with gymnasium
    kwargs: dict[str, Any] = dict(spec.make_kwargs)
    if spec.backend is Backend.METAWORLD:
        kwargs["seed"] = seed
    if render_size is not None:
        kwargs["render_mode"] = "rgb_array"
        if spec.backend is not Backend.HIGHWAY:
            kwargs.update(width=render_size, height=render_size)
    with warnings.catch_warnings():
        if spec.backend is Backend.HIGHWAY:  # merge-v0 and roundabout-v0 warn that a v1 exists
            warnings.simplefilter("ignore")
        return gym.make(spec.gym_id or env_id, **kwargs)
