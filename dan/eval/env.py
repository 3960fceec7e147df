"""The Gymnasium environment ``dan/Maze-v0`` and its lockstep vector form.

An episode is one of the fixed episodes of ``dan.sim.episodes`` (world, initial-belief set, true
start), picked by ``reset(options={"index": i, "episode": k})``; with no options the env draws
``(i, k)`` from its ``np_random`` (seeded by ``reset(seed=...)``), so Gymnasium's determinism
checks hold. Dynamics, reward and termination are ``dan.sim``'s tables: +20 on entering the goal
(terminated), -10 on a collision, -0.1 otherwise, and ``truncated`` after ``max_steps`` = 238.

The observation is what the task gives the robot (``dan.sim.tasks``), a ``Dict``:

- ``map`` (n, n) int8 ``[y, x]``: the full map (A, B, C) or walls only (D);
- ``goal`` (2,) int64: the goal cell (x, y);
- ``belief`` (4, n, n) float32 ``[θ, y, x]``: the initial belief, uniform over its set (constant
  within an episode, so every observation carries what the robot was given at reset);
- then by task: ``state`` (Discrete 1444: A), ``bits`` ((3,) int8 front-left, front, front-right
  occupancy, the task's bit variant: B) or ``image`` ((H, W, 3) uint8 robot camera, rendered
  online by ``dan.render.CameraRenderer``: C, D). The camera is the ``camera`` argument (a
  ``CameraSpec`` or its dict; default the default 80 x 40 camera): a trained run's eval passes the
  camera its dataset was rendered with (``dan.eval.runs``).

``info`` holds ground truth the robot must not use, for reference policies and metrics:
``state``, ``bits_all``, ``collided``, ``revealed`` (obstacle cells missing from the robot's map
seen for the first time in this observation; only Task D has any), ``env_index``,
``episode_index``, ``t``, and ``is_success`` (the goal was reached: what SB3's and LeRobot's
evaluation loops read). No key is one a standard wrapper writes (``RecordEpisodeStatistics``
adds ``episode``), so Gymnasium's wrappers and vector forms apply unchanged.

Registered with ``max_episode_steps=238`` (``gymnasium.make`` adds its ``TimeLimit``, which
agrees with the env's own truncation). ``split`` defaults to ``train``: the test worlds are
asked for by name (``split="test500"``).

``MazeVectorEnv`` steps E such episodes in lockstep over one ``dan.sim.NavBatch`` (numpy) and
renders their images in one pass per step, grouped by world, each world's scene compiled once
and every (world, state) image rendered once (images are a pure function of both). Sub-envs
that finished stay frozen (no autoreset: ``AutoresetMode.DISABLED``) until the next ``reset``.
``MazeEnv`` is the same engine with E = 1, so both forms behave identically by construction.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from dan.errors import DanError
from dan.render.settings import CAMERA, CameraSpec, SceneOptions
from dan.sim import GAMMA, MAX_STEPS, NavBatch, TaskSpec, env_episodes, front_cells, state_xyt, task_spec
from dan.worldgen import GRID, SPLIT_SIZES, World

ENV_ID = "dan/Maze-v0"
N = GRID                   # grid size of every generated world
# Envs reset() draws from when no index is given and the split has no fixed size (ours: gen's defaults).
DEFAULT_SPLIT_ENVS = {"train": 10_000, "val": 1_000}
DEFAULT_EPISODES_PER_ENV = 5   # what `danctl gen` stores per env by default


def observation_space(task: TaskSpec, n: int = N, camera: CameraSpec = CAMERA) -> spaces.Dict:
    """The single-env observation space of ``task`` (see the module docstring)."""
    per_task = {"state": spaces.Discrete(4 * n * n),
                "bits": spaces.MultiBinary(3),
                "image": spaces.Box(0, 255, camera.image_shape, np.uint8)}[task.observation]
    return spaces.Dict({"map": spaces.Box(0, 1, (n, n), np.int8),
                        "goal": spaces.Box(0, n - 1, (2,), np.int64),
                        "belief": spaces.Box(0.0, 1.0, (4, n, n), np.float32),
                        task.observation: per_task})


def check_split(split: str, root_seed: int = 0) -> int | None:
    """Validate ``split`` and ``root_seed`` (DanError naming the choices); the split's fixed size or None.
    (Indices are checked where episodes are drawn: ``dan.sim.env_episodes``.)"""
    if split not in SPLIT_SIZES:
        raise DanError(f"unknown split {split!r}; choose one of {', '.join(SPLIT_SIZES)}")
    if root_seed < 0:
        raise DanError(f"seed must be non-negative, got {root_seed}")
    return SPLIT_SIZES[split]


def render_options(camera: CameraSpec | dict | None, scene: SceneOptions | dict | None) -> tuple[CameraSpec, SceneOptions]:
    """``camera``/``scene`` as given to the env (a spec, its dict as JSON env kwargs hold it, or
    None for the default), validated."""
    try:
        cam = CAMERA if camera is None else camera if isinstance(camera, CameraSpec) else CameraSpec(**camera)
        sc = SceneOptions() if scene is None else scene if isinstance(scene, SceneOptions) else SceneOptions(**scene)
    except TypeError as e:
        raise DanError(f"bad camera or scene options ({e})") from None
    cam.validate()
    sc.validate()
    return cam, sc


class ImageSource:
    """Robot-camera images of many worlds: one ``CameraRenderer`` per world (compiled once),
    each (world, state) rendered once. Renderers share the process's GL context."""

    def __init__(self, camera: CameraSpec = CAMERA, scene: SceneOptions = SceneOptions()) -> None:
        self.camera, self.scene = camera, scene   # a dataset's are in its manifest (dan.datasets.schema.render_settings)
        self._renderers: dict[int, Any] = {}      # id(world) -> CameraRenderer
        self._worlds: dict[int, World] = {}
        self._cache: dict[int, dict[int, np.ndarray]] = {}
        self.frames_rendered = 0

    def keep(self, worlds: Sequence[World]) -> None:
        """Free every world not in ``worlds`` (called on reset)."""
        live = {id(w) for w in worlds}
        for key in [k for k in self._renderers if k not in live]:
            self._renderers.pop(key).close()
            self._worlds.pop(key)
            self._cache.pop(key)

    def images(self, worlds: Sequence[World], states: np.ndarray) -> np.ndarray:
        """(E, H, W, 3) uint8: world e's camera at state e, new states rendered world by world."""
        from dan.render import CameraRenderer  # imported lazily: tasks A and B never need GL

        out = np.empty((len(worlds), *self.camera.image_shape), np.uint8)
        by_world: dict[int, list[int]] = {}
        for e, w in enumerate(worlds):
            by_world.setdefault(id(w), []).append(e)
        for key, rows in by_world.items():
            if key not in self._renderers:
                r = CameraRenderer(self.camera, self.scene)
                r.set_world(worlds[rows[0]])
                self._renderers[key], self._worlds[key], self._cache[key] = r, worlds[rows[0]], {}
            cache = self._cache[key]
            want = np.unique(states[rows])
            new = [int(s) for s in want if int(s) not in cache]
            if new:
                views = self._renderers[key].render(np.asarray(new, np.int64))
                cache.update(zip(new, views))
                self.frames_rendered += len(new)
            for e in rows:
                out[e] = cache[int(states[e])]
        return out

    def close(self) -> None:
        self.keep(())


class _Engine:
    """E fixed episodes of one task stepped in lockstep (the core of both env forms)."""

    def __init__(self, task: str, split: str, root_seed: int, max_steps: int,
                 camera: CameraSpec = CAMERA, scene: SceneOptions = SceneOptions()):
        self.task = task_spec(task)
        self.split, self.root_seed = split, root_seed
        check_split(split, root_seed)
        if max_steps < 1:
            raise DanError(f"max_steps must be >= 1, got {max_steps}")
        self.max_steps = max_steps
        self.camera = camera
        self.images = ImageSource(camera, scene) if self.task.observation == "image" else None
        self._env_cache: dict[int, Any] = {}   # env index -> its EnvEpisodes (kept while the env is live)

    # --- episodes -----------------------------------------------------------------------
    def load(self, index: np.ndarray, episode: np.ndarray) -> None:
        index, episode = np.asarray(index, np.int64), np.asarray(episode, np.int64)
        if (episode < 0).any():
            raise DanError(f"episode must be >= 0, got {int(episode.min())}")
        need: dict[int, int] = {}
        for i, k in zip(index.tolist(), episode.tolist()):
            need[i] = max(need.get(i, 0), k + 1)
        cache = {}
        for i, n in need.items():          # one EnvEpisodes per env: its episodes share the world
            old = self._env_cache.get(i)
            cache[i] = old if old is not None and len(old) >= n else env_episodes(self.split, i, n, self.root_seed)
        self._env_cache = cache
        eps = [cache[i][k] for i, k in zip(index.tolist(), episode.tolist())]
        self.episodes = eps
        self.index, self.episode = index, episode
        self.worlds = [cache[i].world for i in index.tolist()]
        pomdps = [cache[i].pomdp for i in index.tolist()]
        self.batch = NavBatch(pomdps)
        E = len(eps)
        t = self.task
        self.maps = np.stack([t.robot_map(w.occupied, w.walls) for w in self.worlds]).astype(np.int8)
        self.goals = np.array([w.goal for w in self.worlds], np.int64)
        bel = np.stack([e.belief for e in eps]).astype(np.float32)
        self.beliefs = (bel / bel.sum(1, keepdims=True)).reshape(E, 4, N, N)
        self.state = np.array([e.start for e in eps], np.int64)
        self.t = np.zeros(E, np.int64)
        self.done = np.zeros(E, bool)            # terminated or truncated
        self.terminated = np.zeros(E, bool)
        self.ret = np.zeros(E)                   # discounted return
        self.collisions = np.zeros(E, np.int64)
        self.unexpected = np.zeros(E, np.int64)
        self.seen = self.maps.astype(bool)       # obstacle cells the robot knows or has seen
        self.revealed = self._reveal(np.ones(E, bool))
        if self.images is not None:
            self.images.keep(self.worlds)
            self.image = self.images.images(self.worlds, self.state)

    def _reveal(self, rows: np.ndarray) -> np.ndarray:
        """(E,) number of unmapped obstacle cells first seen in the observation at the current
        state (rows where ``rows`` is False count 0); marks them seen."""
        x, y, th = state_xyt(self.state, N)
        cells = front_cells(x, y, th)                               # (E, 3, 2) x, y
        bits = self.batch.bits(self.state, "all").astype(bool)      # (E, 3) true occupancy
        e = np.repeat(np.arange(len(self.state)), 3).reshape(-1, 3)
        cx, cy = np.clip(cells[..., 0], 0, N - 1), np.clip(cells[..., 1], 0, N - 1)
        new = bits & ~self.seen[e, cy, cx] & rows[:, None]
        self.seen[e[new], cy[new], cx[new]] = True
        return new.sum(1)

    # --- stepping -----------------------------------------------------------------------
    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Step every live episode; finished ones stay frozen with reward 0. (reward, collided)."""
        a = np.asarray(actions, np.int64)
        if a.shape != self.state.shape or (a < 0).any() or (a > 3).any():
            raise ValueError(f"actions must be {self.state.shape} ints in 0..3, got {a!r}")
        live = ~self.done
        res = self.batch.step(self.state, a)
        reward = np.where(live, res.reward, 0.0)
        collided = res.collided & live
        self.ret += np.where(live, GAMMA ** self.t * reward, 0.0)
        self.collisions += collided
        self.unexpected += (self.revealed > 0) & live
        self.state = np.where(live, res.state, self.state)
        self.t += live
        self.terminated |= res.done & live
        self.done |= live & (res.done | (self.t >= self.max_steps))
        self.revealed = self._reveal(live & ~self.done)
        if self.images is not None and live.any():
            rows = np.flatnonzero(live)
            self.image[rows] = self.images.images([self.worlds[r] for r in rows], self.state[rows])
        return reward, collided

    def observation(self) -> dict[str, np.ndarray]:
        t = self.task
        # fresh arrays every call: callers keep observations (Gymnasium's check_env tests this)
        obs = {"map": self.maps.copy(), "goal": self.goals.copy(), "belief": self.beliefs.copy()}
        if t.observation == "state":
            obs["state"] = self.state.copy()
        elif t.observation == "bits":
            obs["bits"] = self.batch.bits(self.state, t.bits_variant).astype(np.int8)
        else:
            obs["image"] = self.image.copy()
        return obs

    def info(self, collided: np.ndarray | None = None) -> dict[str, np.ndarray]:
        E = len(self.state)
        return {"state": self.state.copy(), "bits_all": self.batch.bits(self.state, "all").astype(np.int8),
                "collided": np.zeros(E, bool) if collided is None else collided, "revealed": self.revealed.copy(),
                "env_index": self.index.copy(), "episode_index": self.episode.copy(), "t": self.t.copy(),
                "is_success": self.terminated.copy()}

    def close(self) -> None:
        if self.images is not None:
            self.images.close()


def _draw(rng: np.random.Generator, split: str, n_envs: int | None, episodes_per_env: int, size: int):
    n = n_envs or SPLIT_SIZES[split] or DEFAULT_SPLIT_ENVS[split]
    return rng.integers(n, size=size), rng.integers(episodes_per_env, size=size)


class MazeEnv(gym.Env):
    """One navigation episode of task A-D (``gymnasium.make("dan/Maze-v0", task="D")``)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 4}

    def __init__(self, task: str = "B", split: str = "train", root_seed: int = 0, max_steps: int = MAX_STEPS,
                 n_envs: int | None = None, episodes_per_env: int = DEFAULT_EPISODES_PER_ENV,
                 render_mode: str | None = None, camera: CameraSpec | dict | None = None,
                 scene: SceneOptions | dict | None = None):
        """``n_envs``, ``episodes_per_env``: the range ``reset`` draws from without options;
        ``camera``, ``scene``: what images are rendered with (default: the default camera)."""
        if render_mode not in (None, "rgb_array"):
            raise DanError(f"unknown render_mode {render_mode!r}; choose rgb_array or None")
        cam, sc = render_options(camera, scene)
        self._engine = _Engine(task, split, root_seed, max_steps, cam, sc)
        self.task, self.split = self._engine.task, split
        self.n_envs, self.episodes_per_env = n_envs, episodes_per_env
        self.render_mode = render_mode
        self.observation_space = observation_space(self.task, camera=cam)
        self.action_space = spaces.Discrete(4)
        self._loaded = False

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        options = _reset_options(options)
        if "index" in options:
            i = np.array([_integer("index", options["index"])])
            k = np.array([_integer("episode", options.get("episode", 0))])
        else:
            i, k = _draw(self.np_random, self.split, self.n_envs, self.episodes_per_env, 1)
        self._engine.load(i, k)
        self._loaded = True
        return self._obs(), self._info()

    def step(self, action):
        eng = self._engine
        if not self._loaded or eng.done[0]:
            raise RuntimeError("step() on a finished or unstarted episode; call reset() first")
        if isinstance(action, np.ndarray) and action.ndim == 0:
            action = action[()]
        if isinstance(action, (bool, np.bool_)) or not isinstance(action, (int, np.integer)):
            raise DanError(f"step() takes an action 0..3 (an integer), got {action!r}")
        reward, collided = eng.step(np.array([int(action)]))
        return (self._obs(), float(reward[0]), bool(eng.terminated[0]), bool(eng.done[0] and not eng.terminated[0]),
                self._info(collided))

    def _obs(self) -> dict:
        o = {k: v[0].copy() for k, v in self._engine.observation().items()}
        if "state" in o:
            o["state"] = np.int64(o["state"])
        return o

    def _info(self, collided=None) -> dict:
        info = {k: v[0] for k, v in self._engine.info(collided).items()}
        return {k: (v.item() if np.ndim(v) == 0 else v) for k, v in info.items()}

    @property
    def episode(self):
        """The ``dan.sim.Episode`` being played (world, POMDP, belief set, true start)."""
        return self._engine.episodes[0]

    def render(self):
        if self.render_mode != "rgb_array" or not self._loaded:
            return None
        from dan.eval.video import frame
        eng = self._engine
        image = eng.image[0] if eng.images is not None else None
        return frame(eng.worlds[0], int(eng.state[0]), image, eng.beliefs[0], None, int(eng.t[0]))

    def close(self) -> None:
        self._engine.close()


class MazeVectorEnv(VectorEnv):
    """``num_envs`` fixed episodes in lockstep (``gymnasium.make_vec("dan/Maze-v0", num_envs=E,
    vectorization_mode="vector_entry_point", task=...)``). ``reset(options={"index": (E,),
    "episode": (E,)})`` picks them. No autoreset: a finished sub-env is frozen (reward 0, its
    last observation) until the next ``reset``; ``infos["done"]`` says which are."""

    metadata = {"autoreset_mode": AutoresetMode.DISABLED, "render_modes": []}

    def __init__(self, num_envs: int, task: str = "B", split: str = "train", root_seed: int = 0,
                 max_steps: int = MAX_STEPS, n_envs: int | None = None,
                 episodes_per_env: int = DEFAULT_EPISODES_PER_ENV, camera: CameraSpec | dict | None = None,
                 scene: SceneOptions | dict | None = None, max_episode_steps: int | None = None):
        """``max_episode_steps``: what ``make_vec`` passes from the registration (there is no
        TimeLimit wrapper around a vector entry point); when given it is the step limit."""
        if max_episode_steps is not None:
            max_steps = max_episode_steps
        if num_envs < 1:
            raise DanError(f"num_envs must be >= 1, got {num_envs}")
        cam, sc = render_options(camera, scene)
        self._engine = _Engine(task, split, root_seed, max_steps, cam, sc)
        self.task, self.split = self._engine.task, split
        self.num_envs = num_envs
        self.n_envs, self.episodes_per_env = n_envs, episodes_per_env
        self.single_observation_space = observation_space(self.task, camera=cam)
        self.single_action_space = spaces.Discrete(4)
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self.action_space = batch_space(self.single_action_space, num_envs)
        self._loaded = False

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        options = _reset_options(options)
        if "index" in options:
            i = _integers("index", options["index"])
            k = _integers("episode", options.get("episode", np.zeros_like(i)))
            if i.shape != (self.num_envs,) or k.shape != (self.num_envs,):
                raise DanError(f"reset options index and episode must have {self.num_envs} entries each")
        else:
            i, k = _draw(self.np_random, self.split, self.n_envs, self.episodes_per_env, self.num_envs)
        self._engine.load(i, k)
        self._loaded = True
        return self._engine.observation(), self._infos()

    def step(self, actions):
        if not self._loaded:
            raise RuntimeError("step() before reset()")
        eng = self._engine
        a = np.asarray(actions)
        if a.dtype.kind not in "iu":
            raise DanError(f"step() takes integer actions 0..3, got dtype {a.dtype}")
        reward, collided = eng.step(a)
        truncated = eng.done & ~eng.terminated
        return eng.observation(), reward, eng.terminated.copy(), truncated, self._infos(collided)

    def _infos(self, collided=None) -> dict:
        info = self._engine.info(collided)
        info["done"] = self._engine.done.copy()
        return info

    @property
    def episodes(self):
        """The ``dan.sim.Episode`` of each sub-env."""
        return self._engine.episodes

    @property
    def engine(self) -> _Engine:
        """Per-episode tallies (``ret``, ``collisions``, ``unexpected``, ``t``, ``terminated``) for eval."""
        return self._engine

    def close_extras(self, **kwargs) -> None:
        self._engine.close()


def _reset_options(options) -> dict:
    """``reset``'s options: None or a dict of ``index`` (and ``episode``); anything else is refused
    rather than ignored (an ignored option would play a random episode instead of the one asked)."""
    if options is None:
        return {}
    if not isinstance(options, dict):
        raise DanError(f"reset options must be a dict like {{'index': i, 'episode': k}}, got {type(options).__name__}")
    unknown = sorted(map(str, set(options) - {"index", "episode"}))
    if unknown:
        raise DanError(f"unknown reset option(s) {', '.join(unknown)}; options are index and episode")
    if "episode" in options and "index" not in options:
        raise DanError("reset option episode needs index (the env whose episode it is)")
    return options


def _integer(name: str, v) -> int:
    if isinstance(v, np.ndarray) and v.ndim == 0:
        v = v[()]
    if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, np.integer)):
        raise DanError(f"reset option {name} must be an integer, got {v!r}")
    return int(v)


def _integers(name: str, v) -> np.ndarray:
    a = np.asarray(v)
    if a.dtype.kind not in "iu":
        raise DanError(f"reset option {name} must be integers, got {a.dtype} values")
    return a.astype(np.int64).reshape(-1)


def register() -> None:
    """Register ``dan/Maze-v0`` with Gymnasium (done on ``import dan.eval``; idempotent)."""
    if ENV_ID not in gym.registry:
        gym.register(id=ENV_ID, entry_point="dan.eval.env:MazeEnv", max_episode_steps=MAX_STEPS,
                     vector_entry_point="dan.eval.env:MazeVectorEnv", disable_env_checker=False)
