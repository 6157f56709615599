"""
``FQE``: fitted Q evaluation, the value of a trained model's policy estimated from a dataset, without an environment.

The equations, what the estimate approximates and its biases are on the docs page ``docs/guide/fqe.rst``.
"""

from __future__ import annotations

import io
import pathlib
import time
from typing import Any, TypeVar

import minari
import numpy as np
import torch as th
from stable_baselines3.common import save_util as sb3_save_util
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.type_aliases import MaybeCallback
from stable_baselines3.common.utils import get_device
from torch import nn
from torch.nn import functional as F

from sb3_adt.common import callbacks, save_util
from sb3_adt.common.datasets import OfflineData
from sb3_adt.common.episode_actions import CONTEXT_ACTIONS_FROM, policy_actions
from sb3_adt.common.offline_algorithm import OfflineAlgorithm
from sb3_adt.common.validation import check_int, check_net_arch, check_positive, check_range, load_checked_data
from sb3_adt.critics.iql import mlp

SelfFQE = TypeVar("SelfFQE", bound="FQE")

#: The models FQE evaluates.
EVALUATED = "VADT, GADT, DT, IQL or HIQL"


class QNetwork(nn.Module):
    """
    ``Q(s, a)``: an MLP on ``[normalized s ; a]``, ``s`` the dataset's flat state (every part of a goal dict) and
    ``a`` the action scaled to [-1, 1], as the policies output it.

    :param state_dim: dimension of the flat state
    :param action_dim: dimension of the action
    :param net_arch: hidden layers
    """

    state_mean: th.Tensor
    state_std: th.Tensor

    def __init__(self, state_dim: int, action_dim: int, net_arch: list[int]) -> None:
        super().__init__()
        self.net = mlp(state_dim + action_dim, 1, net_arch)
        self.register_buffer("state_mean", th.zeros(state_dim))
        self.register_buffer("state_std", th.ones(state_dim))

    def forward(self, states: th.Tensor, actions: th.Tensor) -> th.Tensor:
        normalized = (states - self.state_mean) / self.state_std
        return self.net(th.cat([normalized, actions], dim=-1)).squeeze(-1)


class FQE:
    """
    Fitted Q evaluation (Le et al., 2019; d3rlpy's ``FQE``) of a trained model's policy on a Minari dataset.

    A Q network of the model's own policy ``pi`` is regressed on the dataset's transitions, with ``pi``'s action at
    the next state and a target network copied every ``target_update_interval`` steps::

        Q(s, a) <- r * reward_scale + gamma * (1 - terminated) * Q_target(s', pi(s'))

    Only terminations end the bootstrap (a time-limit truncation does not), so the value is the infinite-horizon
    discounted return. ``pi(s')`` is computed once, when FQE is built, in batches: the policy is fixed, so the
    iteration is an MLP regression. A transformer's context at ``s'`` is the dataset episode's own history with the
    policy's prompts (:mod:`sb3_adt.common.episode_actions`). :meth:`estimate` is ``Q(s_0, pi(s_0))`` averaged
    over the dataset's episodes, in the env's reward units. The equations, the biases and the measured accuracy
    are on the docs page "Choosing a policy without an environment".

    :param model: the trained model to evaluate (VADT, GADT, DT, IQL or HIQL); None only when loading
    :param dataset: a Minari dataset id, a ``MinariDataset`` or an :class:`OfflineData`, with the model's spaces
    :param gamma: discount factor of the estimated value
    :param learning_rate: Adam learning rate of the Q network (d3rlpy: 1e-4)
    :param batch_size: transitions per gradient step
    :param net_arch: hidden layers of the Q network (default [256, 256], d3rlpy's)
    :param target_update_interval: gradient steps between two copies of the Q network into its target (d3rlpy: 100)
    :param reward_scale: the Q network regresses ``reward * reward_scale`` and :meth:`estimate` divides by it (None:
        the model's ``reward_scale``). The model's ``reward_shift`` is not applied: under terminations its share of
        the value depends on when the policy's episodes end, so it could not be undone from the value alone
    :param context_actions_from: the past actions in a transformer's context at ``s'``: ``"dataset"`` the episode's
        own, ``"policy"`` the policy's own actions at the episode's earlier states (see
        :func:`~sb3_adt.common.episode_actions.policy_actions`; the docs page compares the two)
    :param context_len: the steps of a transformer's context at ``s'`` (None: the policy's own; 1: the current
        state alone)
    :param download: download a dataset id that is not present locally
    :param tensorboard_log: the log location for tensorboard (if None, no logging)
    :param verbose: 0 no output, 1 info, 2 debug
    :param seed: seed of the Q network's initialization and of the minibatches (None: random)
    :param device: device (cpu, cuda, ...)
    """

    def __init__(
        self,
        model: OfflineAlgorithm | None = None,
        dataset: str | minari.MinariDataset | OfflineData | None = None,
        gamma: float = 0.99,
        learning_rate: float = 1e-4,
        batch_size: int = 256,
        net_arch: list[int] | None = None,
        target_update_interval: int = 100,
        reward_scale: float | None = None,
        context_actions_from: str = "dataset",
        context_len: int | None = None,
        download: bool = False,
        tensorboard_log: str | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "auto",
    ) -> None:
        check_range("gamma", gamma, 0.0, 1.0, low_open=True, high_open=True)
        check_positive("learning_rate", learning_rate)
        check_int("batch_size", batch_size)
        check_net_arch("net_arch", net_arch)
        check_int("target_update_interval", target_update_interval)
        if context_actions_from not in CONTEXT_ACTIONS_FROM:
            raise ValueError(
                f"context_actions_from must be one of {CONTEXT_ACTIONS_FROM}, got {context_actions_from!r}: "
                "'dataset' puts the episode's own actions in the context, 'policy' the policy's own actions."
            )
        if context_len is not None:
            check_int("context_len", context_len)
        if reward_scale is not None:
            check_positive("reward_scale", reward_scale)
        if model is not None and not isinstance(model, OfflineAlgorithm):
            raise TypeError(
                f"FQE evaluates a trained sb3_adt model ({EVALUATED}), got a {type(model).__name__}. Load the zip "
                "with its class first, e.g. VADT.load('model.zip'), or use sb3_adt.fqe.load_model('model.zip')."
            )
        if (model is None) != (dataset is None):
            raise ValueError(
                "FQE needs both the model to evaluate and the dataset to evaluate it on: "
                "FQE(model, dataset='<minari id>'); a saved FQE is read with FQE.load(path)."
            )
        self.gamma = gamma
        self.learning_rate = learning_rate
        self.batch_size = batch_size
        self.net_arch = [256, 256] if net_arch is None else list(net_arch)
        self.target_update_interval = target_update_interval
        self.reward_scale = reward_scale
        self.context_actions_from = context_actions_from
        self.context_len = context_len
        self.tensorboard_log = tensorboard_log
        self.verbose = verbose
        self.seed = seed
        self.device = get_device(device)
        self.num_timesteps = 0
        self._n_updates = 0
        self._total_timesteps = 0
        self._num_timesteps_at_start = 0
        self.start_time = 0
        self._logger: Logger | None = None
        self._custom_logger = False
        #: What was evaluated: the model's algorithm and steps, the dataset's id and fingerprint (saved with FQE).
        self.evaluated: dict[str, Any] = {}
        self.model: OfflineAlgorithm | None = None
        self.data: OfflineData | None = None
        self.q_net: QNetwork | None = None
        if model is not None:
            data = load_checked_data(dataset, download, context_len=1)
            assert data is not None
            self._attach(model, data)

    # ---- set-up ---------------------------------------------------------------------------------------------

    def _attach(self, model: OfflineAlgorithm, data: OfflineData) -> None:
        """Check the model against the data, compute the policy's actions once, and build the Q network."""
        if model.observation_space != data.observation_space or model.action_space != data.action_space:
            trained_on = getattr(model, "dataset_id", None)
            hint = f" (it was trained on '{trained_on}')" if trained_on else ""
            raise ValueError(
                f"The {type(model).__name__} model's spaces ({model.observation_space}, {model.action_space}) do "
                f"not match those of dataset '{data.dataset_id}' ({data.observation_space}, {data.action_space}): "
                f"evaluate the model on a dataset of the env it acts in{hint}."
            )
        if self.reward_scale is None:
            self.reward_scale = float(getattr(model, "reward_scale", 1.0))
        self.model, self.data = model, data
        started = time.perf_counter()
        acted = policy_actions(
            model.policy, data, context_actions_from=self.context_actions_from, context_len=self.context_len
        )
        #: Seconds spent computing the policy's actions at every next state (once per FQE).
        self.policy_actions_seconds = time.perf_counter() - started
        to = lambda x: th.as_tensor(np.asarray(x, dtype=np.float32), device=self.device)  # noqa: E731
        scaled = np.clip(model.policy.scale_action(data.actions), -1.0, 1.0)
        self._states, self._next_states = to(data.states), to(data.next_states)
        self._actions, self._next_actions = to(scaled), to(acted.next_actions)
        self._rewards = to(data.rewards * self.reward_scale)
        # Only a termination ends the bootstrap: a time-limit truncation's next state has a value.
        self._not_done = to(1.0 - data.terminations.astype(np.float32))
        self.initial_states = to(data.states[data.episode_starts])
        self.initial_actions = to(acted.initial_actions)
        self.evaluated = {
            "algorithm": type(model).__name__,
            "num_timesteps": int(model.num_timesteps),
            "dataset_id": data.dataset_id,
            "dataset_fingerprint": data.fingerprint(),
        }
        if self.q_net is None:
            self._build(data.states.shape[1], scaled.shape[1])
            assert self.q_net is not None
            mean, std = data.state_stats()
            self.q_net.state_mean.copy_(to(mean))
            self.q_net.state_std.copy_(to(std))
            self.q_net_target.load_state_dict(self.q_net.state_dict())
        self._generator = th.Generator()
        self._generator.manual_seed(int(np.random.default_rng(self.seed).integers(2**62)))

    def _build(self, state_dim: int, action_dim: int) -> None:
        self.state_dim, self.action_dim = state_dim, action_dim
        # The caller's random state is left as it was: FQE run beside a training run (the checkpoint callback)
        # must not change what the run draws next.
        with th.random.fork_rng(devices=[self.device] if self.device.type == "cuda" else []):
            if self.seed is not None:
                th.manual_seed(self.seed)
            self.q_net = QNetwork(state_dim, action_dim, self.net_arch).to(self.device)
            self.q_net_target = QNetwork(state_dim, action_dim, self.net_arch).to(self.device)
        self.q_net_target.load_state_dict(self.q_net.state_dict())
        self.q_net_target.requires_grad_(False)
        self.optimizer = th.optim.Adam(self.q_net.parameters(), lr=self.learning_rate)

    # ---- SB3's learn plumbing (logger, callbacks, progress bar) ---------------------------------------------

    @property
    def logger(self) -> Logger:
        """The logger of the last ``learn`` (SB3's, under ``train/``), or the one given to :meth:`set_logger`."""
        if self._logger is None:
            from stable_baselines3.common.utils import configure_logger

            self._logger = configure_logger(self.verbose, self.tensorboard_log, "FQE")
        return self._logger

    def set_logger(self, logger: Logger) -> None:
        """
        Use ``logger`` in every later ``learn`` (SB3's ``set_logger``).

        :param logger: the logger
        """
        self._logger, self._custom_logger = logger, True

    def get_env(self) -> None:
        """None: FQE never steps an env (SB3's callbacks ask for it)."""
        return None

    def _require_data(self) -> None:
        if self.model is None or self.q_net is None:
            raise ValueError(
                "This FQE has no model and dataset (a saved FQE keeps only its Q network): estimate() works, and "
                "to train it further pass them to FQE.load(path, model=..., dataset=...)."
            )

    def train_step(self) -> dict[str, th.Tensor]:
        """One gradient step: ``Q(s, a) <- r + gamma * (1 - terminated) * Q_target(s', pi(s'))`` on a minibatch."""
        assert self.q_net is not None
        rows = th.randint(len(self._rewards), (self.batch_size,), generator=self._generator).to(self.device)
        with th.no_grad():
            next_q = self.q_net_target(self._next_states[rows], self._next_actions[rows])
            target = self._rewards[rows] + self.gamma * self._not_done[rows] * next_q
        q = self.q_net(self._states[rows], self._actions[rows])
        loss = F.mse_loss(q, target)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.optimizer.step()
        self._n_updates += 1
        if self._n_updates % self.target_update_interval == 0:
            self.q_net_target.load_state_dict(self.q_net.state_dict())
        return {"loss": loss.detach(), "q_mean": q.detach().mean()}

    def learn(
        self: SelfFQE,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 1000,
        tb_log_name: str = "FQE",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfFQE:
        """
        Train the Q network for ``total_timesteps`` gradient steps.

        :param total_timesteps: gradient steps
        :param callback: callback(s) called after every gradient step (SB3's, e.g. ``CheckpointCallback``)
        :param log_interval: gradient steps between two logger dumps (``train/loss``, ``train/estimate``)
        :param tb_log_name: the name of the run for TensorBoard logging
        :param reset_num_timesteps: whether or not to reset the current timestep number
        :param progress_bar: display a progress bar using tqdm and rich
        """
        self._require_data()
        check_int("total_timesteps", total_timesteps, 0)
        total_timesteps, callback = callbacks.setup_learn(
            self, total_timesteps, callback, reset_num_timesteps, tb_log_name, progress_bar
        )
        callback.on_training_start(locals(), globals())
        while self.num_timesteps < total_timesteps:
            logs: dict[str, Any] = self.train_step()
            self.num_timesteps += 1
            callback.update_locals(locals())
            if not callback.on_step():
                break
            if log_interval is not None and log_interval > 0 and self.num_timesteps % log_interval == 0:
                callbacks.dump_logs(self, {**logs, "estimate": self.estimate()})
        callback.on_training_end()
        return self

    # ---- the estimate ---------------------------------------------------------------------------------------

    def initial_values(self) -> np.ndarray:
        """``Q(s_0, pi(s_0)) / reward_scale`` of each dataset episode's first state (with its goal), (E,)."""
        if self.q_net is None:
            raise ValueError("This FQE has no Q network: build it with a model and a dataset, or FQE.load(path).")
        with th.no_grad():
            values = self.q_net(self.initial_states, self.initial_actions)
        return values.cpu().numpy().astype(np.float64) / float(self.reward_scale or 1.0)

    def estimate(self) -> float:
        """
        The policy's discounted value in the env's reward units, averaged over the dataset's initial states (each
        with its episode's goal, for goal data): the mean of :meth:`initial_values`.
        """
        return float(self.initial_values().mean())

    # ---- saving and loading ---------------------------------------------------------------------------------

    _SAVED = ("gamma", "learning_rate", "batch_size", "net_arch", "target_update_interval", "reward_scale",
              "context_actions_from", "context_len", "tensorboard_log", "verbose", "seed", "num_timesteps",
              "_n_updates", "evaluated", "state_dim", "action_dim")  # fmt: skip

    def save(self, path: str | pathlib.Path | io.BufferedIOBase) -> None:
        """
        Save the Q network, its target and optimizer, the initial states and the policy's actions there, and the
        arguments to a zip (atomically, as the models' ``save``); a loaded FQE estimates without model or dataset.

        :param path: the file (``.zip`` is appended when it has no suffix), or a binary stream
        """
        if self.q_net is None:
            raise ValueError("This FQE has no Q network to save.")
        data = {name: getattr(self, name) for name in self._SAVED}
        params = {name: getattr(self, name).state_dict() for name in ("q_net", "q_net_target", "optimizer")}
        variables = {"initial_states": self.initial_states, "initial_actions": self.initial_actions}
        metadata = {"format": save_util.METADATA_FORMAT, "algorithm": "FQE", "evaluated": self.evaluated,
                    "num_timesteps": self.num_timesteps, "versions": save_util.package_versions()}  # fmt: skip

        def write(file: io.BufferedIOBase) -> None:
            sb3_save_util.save_to_zip_file(file, data=data, params=params, pytorch_variables=variables)
            save_util.add_metadata(file, metadata)

        save_util.write_model_file(path, write)

    @classmethod
    def load(
        cls: type[SelfFQE],
        path: str | pathlib.Path | io.BufferedIOBase,
        model: OfflineAlgorithm | None = None,
        dataset: str | minari.MinariDataset | OfflineData | None = None,
        download: bool = False,
        device: th.device | str = "auto",
    ) -> SelfFQE:
        """
        Load an FQE saved by :meth:`save`. Without ``model`` and ``dataset`` it estimates; with both it also trains
        on (the policy's actions are computed again from them).

        :param path: the zip (``.zip`` is tried when missing) or a binary stream
        :param model: the evaluated model, to train on
        :param dataset: the dataset, to train on
        :param download: download a dataset id that is not present locally
        :param device: device to load on
        """
        path, _ = save_util.prepare_load(path, cls)
        data, params, variables = sb3_save_util.load_from_zip_file(path, device=device)
        assert data is not None and variables is not None
        fqe = cls(device=device)
        for name in cls._SAVED:
            setattr(fqe, name, data.get(name, getattr(fqe, name, None)))
        fqe._build(fqe.state_dim, fqe.action_dim)
        for name, state in params.items():
            getattr(fqe, name).load_state_dict(state)
        fqe.initial_states = variables["initial_states"].to(fqe.device)
        fqe.initial_actions = variables["initial_actions"].to(fqe.device)
        if (model is None) != (dataset is None):
            raise ValueError("To train a loaded FQE on, pass both model= and dataset= to FQE.load.")
        if model is not None:
            loaded = load_checked_data(dataset, download, context_len=1)
            assert loaded is not None
            fqe._attach(model, loaded)
        return fqe
