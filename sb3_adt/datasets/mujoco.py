"""
MuJoCo locomotion datasets (D4RL / Minari ``mujoco/*`` style) from Stable-Baselines3 behavior policies.

Levels:

- ``medium`` / ``expert``: episodes of a given SB3 policy (zip), its own action sampling, optional Gaussian
  action noise on top;
- ``medium-replay``: the replay buffer of the training run that produced the medium policy (an ``.npz``
  with ``observations, next_observations, actions, rewards, dones, timeouts``), with its terminations and
  time-limit truncations;
- ``medium-expert``: medium episodes followed by as many expert episodes.

Reference scores (for ``minari.get_normalized_score``) are the mean return of uniform random actions and of
the expert policy (deterministic actions), measured on the evaluation env, or passed in.

When no behavior policy is at hand, :func:`train_behavior_policy` trains one with SB3 SAC up to a target
return and saves its replay buffer in the format above. That is slow on a CPU: SAC runs ~75 env steps/s
here on Hopper-v5, so a medium Hopper policy (~120k steps) takes about half an hour.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, cast

import gymnasium as gym
import minari
import numpy as np

from sb3_adt.datasets._writer import check_can_write, evaluate_returns, make_episode_buffer, recipe, write_dataset

#: short name -> Gymnasium id
MUJOCO_ENVS: dict[str, str] = {
    "hopper": "Hopper-v5",
    "walker2d": "Walker2d-v5",
    "halfcheetah": "HalfCheetah-v5",
}
LEVELS = ("medium", "expert", "medium-replay", "medium-expert")
#: Where default behavior policies are looked up when no ``behavior_dir`` is passed: the folder named by the
#: environment variable ``SB3_ADT_BEHAVIOR_DIR``, else ``behavior`` in the working directory (read when a recipe
#: runs, so that setting the variable later counts).
DEFAULT_BEHAVIOR_DIR = Path("behavior")
BEHAVIOR_DIR_VARIABLE = "SB3_ADT_BEHAVIOR_DIR"


def default_behavior_dir() -> Path:
    """``$SB3_ADT_BEHAVIOR_DIR`` if set, else :data:`DEFAULT_BEHAVIOR_DIR`."""
    return Path(os.environ.get(BEHAVIOR_DIR_VARIABLE) or DEFAULT_BEHAVIOR_DIR)


DEFAULT_N_EPISODES = 200


def resolve_env(env: str) -> tuple[str, str]:
    """
    Map a short name (``hopper``) or a Gymnasium id (``Hopper-v5``) to (short name, Gymnasium id).

    :param env: short name or id
    :return: (name used in dataset ids and file names, Gymnasium id)
    """
    if env.lower() in MUJOCO_ENVS:
        return env.lower(), MUJOCO_ENVS[env.lower()]
    for name, env_id in MUJOCO_ENVS.items():
        if env == env_id:
            return name, env_id
    # Any other registered id: name it after the id without its version.
    gym.spec(env)
    return env.split("/")[-1].rsplit("-v", 1)[0].lower(), env


def default_behavior_file(env_name: str, kind: str, behavior_dir: str | Path | None = None) -> Path | None:
    """
    Path of a default behavior file (``<env>-<kind>-sac.zip`` or ``<env>-medium-replay.npz``) if it exists.

    :param env_name: short env name (``hopper``)
    :param kind: ``"medium"``, ``"expert"`` or ``"medium-replay"``
    :param behavior_dir: directory to look in, default :func:`default_behavior_dir`
    :return: the path, or None when there is no such file
    """
    directory = Path(behavior_dir) if behavior_dir is not None else default_behavior_dir()
    file_name = f"{env_name}-medium-replay.npz" if kind == "medium-replay" else f"{env_name}-{kind}-sac.zip"
    path = directory / file_name
    return path if path.is_file() else None


def load_sb3_policy(path: str | Path, env: gym.Env, algo: str = "sac") -> Any:
    """
    Load an SB3 model for inference on ``env``.

    The spaces of ``env`` and a constant learning rate are passed as custom objects, so zips saved by older
    SB3 versions with older spaces (the rl-zoo3 agents of the behavior README) load too.

    :param path: the ``.zip`` file
    :param env: the environment it will act in
    :param algo: SB3 algorithm name (``sac``, ``td3``, ``ppo``, ...)
    :return: the model (has ``predict``)
    """
    import stable_baselines3

    classes = {name.lower(): getattr(stable_baselines3, name) for name in ("SAC", "TD3", "DDPG", "PPO", "A2C")}
    if algo.lower() not in classes:
        raise ValueError(f"Unknown SB3 algorithm {algo!r}, choose one of {sorted(classes)}")
    custom_objects = {
        "observation_space": env.observation_space,
        "action_space": env.action_space,
        "learning_rate": 0.0,
        "lr_schedule": lambda _: 0.0,
    }
    return classes[algo.lower()].load(str(path), device="cpu", custom_objects=custom_objects)


class SB3PolicyFn:
    """
    Observation -> action callable around an SB3 model, with optional Gaussian action noise.

    :param model: SB3 model
    :param action_space: Box action space of the env
    :param deterministic: use the model's deterministic actions instead of sampling them
    :param action_noise: std of Gaussian noise added to actions, relative to half the action range
    :param rng: generator of the noise
    """

    def __init__(
        self,
        model: Any,
        action_space: gym.spaces.Box,
        deterministic: bool,
        action_noise: float = 0.0,
        rng: np.random.Generator | None = None,
    ) -> None:
        self.model = model
        self.low, self.high = action_space.low, action_space.high
        self.deterministic = deterministic
        self.action_noise = action_noise
        self.rng = rng if rng is not None else np.random.default_rng(0)

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        action, _ = self.model.predict(obs, deterministic=self.deterministic)
        if self.action_noise > 0:
            half_range = (self.high - self.low) / 2.0
            action = action + self.action_noise * half_range * self.rng.standard_normal(action.shape)
        return np.clip(action, self.low, self.high).astype(np.float32)


def rollout_episodes(
    env: gym.Env,
    policy: SB3PolicyFn,
    n_episodes: int,
    seed: int,
    first_id: int = 0,
    progress: bool = False,
    desc: str = "rollout",
) -> list:
    """
    Roll out whole episodes of ``policy`` in ``env`` as Minari episode buffers.

    :param env: environment with a time limit
    :param policy: observation -> action
    :param n_episodes: number of episodes
    :param seed: seed of the first reset (later resets continue its stream) and of SB3's torch sampling
    :param first_id: id of the first episode (ids are sequential within a dataset)
    :param progress: show a progress bar
    :param desc: label of the progress bar
    :return: episode buffers
    """
    import torch
    from tqdm.auto import tqdm

    episodes = []
    # SB3 samples stochastic actions from torch's global generator: seed it for reproducible data, in a
    # forked state so that the caller's torch randomness is left as it was.
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        for episode in tqdm(range(n_episodes), desc=desc, disable=not progress):
            episode_seed = seed if episode == 0 else None
            obs, _ = env.reset(seed=episode_seed)
            observations, actions, rewards, terminations, truncations = [obs], [], [], [], []
            done = False
            while not done:
                action = policy(obs)
                obs, reward, terminated, truncated, _ = env.step(action)
                observations.append(obs)
                actions.append(action)
                rewards.append(float(reward))
                terminations.append(terminated)
                truncations.append(truncated)
                done = terminated or truncated
            episodes.append(
                make_episode_buffer(
                    episode_id=first_id + episode,
                    observations=np.stack(observations),
                    actions=np.stack(actions),
                    rewards=np.array(rewards),
                    terminations=np.array(terminations),
                    truncations=np.array(truncations),
                    seed=episode_seed,
                )
            )
    return episodes


def replay_buffer_episodes(path: str | Path, observation_dtype: Any = np.float64, first_id: int = 0) -> list:
    """
    Cut a saved replay buffer (``.npz``, transitions in collection order, single env) into episode buffers.

    Terminations are ``dones & ~timeouts`` and truncations ``timeouts``; an unfinished last episode ends with
    a truncation. Each episode's T+1 observations are its ``observations`` plus the last ``next_observations``
    (the true final state, also after a time limit).

    :param path: the ``.npz`` file with ``observations, next_observations, actions, rewards, dones, timeouts``
    :param observation_dtype: dtype to store observations with (the env's observation dtype)
    :param first_id: id of the first episode
    :return: episode buffers
    """
    data = np.load(path)
    missing = {"observations", "next_observations", "actions", "rewards", "dones", "timeouts"} - set(data.files)
    if missing:
        raise ValueError(f"Replay buffer {path} lacks the arrays {sorted(missing)}")

    def flat(name: str) -> np.ndarray:
        array = data[name]
        # SB3's ReplayBuffer keeps an n_envs axis; a single env's buffer has it of size 1.
        per_step_scalar = name in ("rewards", "dones", "timeouts")
        if array.ndim >= (2 if per_step_scalar else 3) and array.shape[1] == 1:
            array = array[:, 0]
        return array

    observations, next_observations = flat("observations"), flat("next_observations")
    actions, rewards = flat("actions"), flat("rewards").astype(np.float64)
    dones, timeouts = flat("dones").astype(bool), flat("timeouts").astype(bool)
    terminations = dones & ~timeouts
    truncations = timeouts.copy()
    ends: list[int | np.integer] = list(np.flatnonzero(dones))
    if len(dones) and not dones[-1]:
        truncations[-1] = True
        ends.append(len(dones) - 1)
    episodes: list = []
    start = 0
    for end in ends:
        obs = np.concatenate([observations[start : end + 1], next_observations[end : end + 1]])
        episodes.append(
            make_episode_buffer(
                episode_id=first_id + len(episodes),
                observations=obs.astype(observation_dtype),
                actions=actions[start : end + 1].astype(np.float32),
                rewards=rewards[start : end + 1],
                terminations=terminations[start : end + 1],
                truncations=truncations[start : end + 1],
            )
        )
        start = end + 1
    return episodes


def train_behavior_policy(
    env: str,
    target_return: float,
    save_path: str | Path,
    replay_path: str | Path | None = None,
    max_steps: int = 1_000_000,
    eval_freq: int = 5_000,
    n_eval_episodes: int = 5,
    learning_starts: int = 10_000,
    seed: int = 0,
    progress: bool = False,
) -> Path:
    """
    Train an SB3 SAC behavior policy (SB3 defaults) until its deterministic evaluation return reaches a target.

    This is how the medium policies of the default behavior folder were made. It is slow on a CPU (~75 SAC
    steps/s on Hopper-v5 here: a 1500-return Hopper takes ~120k steps, half an hour); pass your own policies when
    you have them.

    :param env: short name or Gymnasium id
    :param target_return: stop at the first evaluation whose mean return reaches it
    :param save_path: where to save the model (``.zip``)
    :param replay_path: where to save the replay buffer (``.npz``, the ``medium-replay`` format); None skips it.
        SB3 stops training before it stores the transition of the stopping step, so the buffer ends one
        transition short of the steps trained, inside an episode (it becomes a truncation)
    :param max_steps: give up after this many environment steps
    :param eval_freq: evaluate every this many steps
    :param n_eval_episodes: episodes per evaluation
    :param learning_starts: random-action warm-up steps of SAC
    :param seed: seed of SAC and of the envs
    :param progress: show SB3's progress bar
    :return: the path of the saved model
    """
    from stable_baselines3 import SAC
    from stable_baselines3.common.callbacks import EvalCallback, StopTrainingOnRewardThreshold
    from stable_baselines3.common.monitor import Monitor

    _, env_id = resolve_env(env)
    train_env = Monitor(gym.make(env_id))
    eval_env = Monitor(gym.make(env_id))
    model = SAC("MlpPolicy", train_env, learning_starts=learning_starts, seed=seed, device="cpu", verbose=0)
    stop = StopTrainingOnRewardThreshold(reward_threshold=target_return, verbose=1)
    callback = EvalCallback(
        eval_env,
        callback_on_new_best=stop,
        eval_freq=eval_freq,
        n_eval_episodes=n_eval_episodes,
        deterministic=True,
        verbose=0,
    )
    model.learn(total_timesteps=max_steps, callback=callback, progress_bar=progress)
    save_path = Path(save_path)
    model.save(save_path)
    if replay_path is not None:
        Path(replay_path).parent.mkdir(parents=True, exist_ok=True)
        buffer = model.replay_buffer
        assert buffer is not None  # SAC builds it in its constructor
        size = buffer.buffer_size if buffer.full else buffer.pos
        # A full circular buffer starts at pos; unroll it into collection order.
        order = (np.arange(size) + (buffer.pos if buffer.full else 0)) % buffer.buffer_size
        np.savez(
            replay_path,
            observations=buffer.observations[order, 0].astype(np.float32),
            next_observations=buffer.next_observations[order, 0].astype(np.float32),
            actions=buffer.actions[order, 0].astype(np.float32),
            rewards=buffer.rewards[order, 0].astype(np.float32),
            dones=buffer.dones[order, 0].astype(bool),
            timeouts=buffer.timeouts[order, 0].astype(bool),
        )
    train_env.close()
    eval_env.close()
    return save_path if save_path.suffix == ".zip" else save_path.with_suffix(".zip")


@recipe
def make_mujoco_dataset(
    env: str = "hopper",
    level: str = "medium",
    n_episodes: int = DEFAULT_N_EPISODES,
    seed: int = 0,
    dataset_id: str | None = None,
    overwrite: bool = False,
    policy: str | Path | None = None,
    expert_policy: str | Path | None = None,
    replay: str | Path | None = None,
    algo: str = "sac",
    deterministic: bool = False,
    action_noise: float = 0.0,
    max_episode_steps: int | None = None,
    ref_min_score: float | None = None,
    ref_max_score: float | None = None,
    n_ref_episodes: int = 10,
    behavior_dir: str | Path | None = None,
    train_target_return: float | None = None,
    train_kwargs: dict[str, Any] | None = None,
    progress: bool = False,
) -> minari.MinariDataset:
    """
    Make a MuJoCo dataset of one level from SB3 behavior policies, in Minari's storage.

    :param env: ``hopper``, ``walker2d``, ``halfcheetah`` (the v5 envs) or another Gymnasium id
    :param level: ``medium``, ``expert``, ``medium-replay`` or ``medium-expert``
    :param n_episodes: episodes rolled out per policy (``medium-expert`` has twice as many; unused for
        ``medium-replay``, which takes the whole buffer)
    :param seed: seed of the env resets, SB3's action sampling and the action noise
    :param dataset_id: Minari id; default ``sb3_adt/<env>-<level>-v0``
    :param overwrite: replace an existing dataset with this id
    :param policy: the medium policy zip (default: ``<env>-medium-sac.zip`` in the behavior folder, if present)
    :param expert_policy: the expert policy zip (default: ``<env>-expert-sac.zip`` in the behavior folder, if
        present); it makes the ``expert`` episodes and measures the max reference score
    :param replay: replay buffer ``.npz`` for ``medium-replay`` (default: ``<env>-medium-replay.npz`` in the
        behavior folder, if present)
    :param algo: SB3 algorithm of the zips
    :param deterministic: roll out deterministic actions instead of sampling them
    :param action_noise: std of extra Gaussian action noise, relative to half the action range
    :param max_episode_steps: time limit of the data and evaluation env (default the env's own, 1000);
        meant for short test datasets
    :param ref_min_score: random-policy return; measured when None
    :param ref_max_score: expert return; measured with ``expert_policy`` when None
    :param n_ref_episodes: episodes averaged by each measured reference score
    :param behavior_dir: where default policies are looked up, default :func:`default_behavior_dir`; also
        where a policy trained by ``train_target_return`` is saved and found again (default
        ``./sb3_adt_behavior``), as ``<env>-sac-target<return>-seed<seed>.zip`` and ``...-replay.npz``
    :param train_target_return: when no medium policy is given or found, train one with SAC to this return
        (slow, see :func:`train_behavior_policy`); its replay buffer then serves ``medium-replay``
    :param train_kwargs: more keyword arguments of :func:`train_behavior_policy` (``max_steps``, ``eval_freq``...)
    :param progress: show progress bars
    :return: the dataset
    """
    if level not in LEVELS:
        raise ValueError(f"Unknown level {level!r}, choose one of {LEVELS}")
    env_name, env_id = resolve_env(env)
    dataset_id = dataset_id or f"sb3_adt/{env_name}-{level}-v0"
    existing = check_can_write(dataset_id, overwrite)
    if existing is not None:
        return existing

    make_kwargs: dict[str, Any] = {} if max_episode_steps is None else {"max_episode_steps": int(max_episode_steps)}
    data_env = gym.make(env_id, **make_kwargs)
    # Data and evaluation share one spec: with a shortened time limit the reference scores must be measured
    # under the same limit to normalize returns of that env.
    eval_env = gym.make(env_id, **make_kwargs)

    needs_medium = level in ("medium", "medium-expert") or (level == "medium-replay" and replay is None)
    policy = policy if policy is not None else default_behavior_file(env_name, "medium", behavior_dir)
    if expert_policy is None:
        expert_policy = default_behavior_file(env_name, "expert", behavior_dir)
    if level == "medium-replay" and replay is None:
        replay = default_behavior_file(env_name, "medium-replay", behavior_dir)
    if needs_medium and (policy is None or (level == "medium-replay" and replay is None)):
        if train_target_return is None:
            what = "replay buffer (--replay)" if level == "medium-replay" else "medium policy (--policy)"
            raise FileNotFoundError(
                f"No {what} for {env_id} was given or found in {behavior_dir or default_behavior_dir()}; pass one, "
                "or pass train_target_return (CLI: --train-target) to train one with SAC (slow)."
            )
        trained_dir = Path(behavior_dir) if behavior_dir is not None else Path("sb3_adt_behavior")
        stem = f"{env_name}-sac-target{train_target_return:g}-seed{seed}"
        replay = trained_dir / f"{stem}-replay.npz"
        policy = trained_dir / f"{stem}.zip"
        # Training takes long: a policy trained earlier with the same target and seed is reused.
        if not (policy.is_file() and replay.is_file()):
            policy = train_behavior_policy(
                env_id, train_target_return, policy, replay, seed=seed, progress=progress, **(train_kwargs or {})
            )
    if level in ("expert", "medium-expert") and expert_policy is None:
        raise FileNotFoundError(f"No expert policy (--expert-policy) for {env_id} was given or found.")
    if ref_max_score is None and expert_policy is None:
        raise FileNotFoundError(
            f"No expert policy for {env_id} to measure the max reference score: pass expert_policy "
            "(--expert-policy) or ref_max_score (--ref-max-score)."
        )

    episodes: list = []
    sources = []
    # MuJoCo's actions are a Box.
    action_space = cast(gym.spaces.Box, data_env.action_space)
    eval_action_space = cast(gym.spaces.Box, eval_env.action_space)
    if level in ("medium", "medium-expert"):
        assert policy is not None  # given, found or trained above
        model = load_sb3_policy(policy, data_env, algo)
        behavior = SB3PolicyFn(model, action_space, deterministic, action_noise, np.random.default_rng(seed))
        episodes += rollout_episodes(data_env, behavior, n_episodes, seed, 0, progress, desc="medium")
        sources.append(f"{n_episodes} episodes of {Path(policy).name}")
    if level in ("expert", "medium-expert"):
        assert expert_policy is not None  # checked above
        model = load_sb3_policy(expert_policy, data_env, algo)
        # A seed of its own, so that the expert half of medium-expert is the expert dataset's episodes.
        expert_rng = np.random.default_rng(seed + 1)
        behavior = SB3PolicyFn(model, action_space, deterministic, action_noise, expert_rng)
        episodes += rollout_episodes(data_env, behavior, n_episodes, seed + 1, len(episodes), progress, desc="expert")
        sources.append(f"{n_episodes} episodes of {Path(expert_policy).name}")
    if level == "medium-replay":
        assert replay is not None  # given, found or trained above
        episodes = replay_buffer_episodes(replay, data_env.observation_space.dtype)
        sources.append(f"the replay buffer {Path(replay).name} ({sum(len(e.rewards) for e in episodes)} transitions)")

    if ref_min_score is None:
        ref_min_score = float(
            evaluate_returns(eval_env, None, n_ref_episodes, seed + 2, progress=progress, desc="random ref").mean()
        )
    if ref_max_score is None:
        assert expert_policy is not None  # checked above
        expert = SB3PolicyFn(load_sb3_policy(expert_policy, eval_env, algo), eval_action_space, True)
        ref_max_score = float(
            evaluate_returns(eval_env, expert, n_ref_episodes, seed + 3, progress=progress, desc="expert ref").mean()
        )

    sampling = "deterministic actions" if deterministic else "sampled actions"
    how = "" if level == "medium-replay" else f" ({sampling}, extra Gaussian action noise std {action_noise})"
    assert eval_env.spec is not None  # gym.make sets it
    description = (
        f"{env_id} {level}: {' + '.join(sources)}{how}. "
        f"Reference scores on {eval_env.spec.id} (time limit {eval_env.spec.max_episode_steps}): random actions "
        f"(min) and the deterministic expert policy (max), over {n_ref_episodes} episodes unless given. Seed {seed}."
    )
    dataset = write_dataset(
        dataset_id,
        episodes,
        env=data_env,
        eval_env=eval_env,
        ref_min_score=ref_min_score,
        ref_max_score=ref_max_score,
        algorithm_name=f"SB3 {algo.upper()} behavior policies" if level != "medium-replay" else "SB3 SAC replay",
        description=description,
        num_episodes_average_score=n_ref_episodes,
        overwrite=overwrite,
    )
    data_env.close()
    eval_env.close()
    return dataset
