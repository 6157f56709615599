"""compile=True: the compiled training steps give the eager losses, resume exactly, and "auto" says what it chose."""

import numpy as np
import pytest
import torch as th
from stable_baselines3.common.callbacks import BaseCallback, CheckpointCallback

from sb3_adt import DT, IQL, VADT
from sb3_adt.common.precision import COMPILE_AUTO_MIN_STEPS, bf16_choice, compile_enabled
from sb3_adt.common.samplers import GoalBatch, TransitionBatch
from sb3_adt.common.training_loop import actor_loss
from sb3_adt.critics.hiql import HIQLCritic
from sb3_adt.critics.iql import IQLCritic

DATASET = "test/pendulum-mixed-v0"
# Dropout stays on (the transformer's default 0.1): its masks must be the eager ones.
SMALL = dict(context_len=5, batch_size=8, critic_steps=10, critic_batch_size=16, warmup_steps=20, seed=0,
             policy_kwargs=dict(d_model=16, n_layers=2))  # fmt: skip
STEPS = 200


def dynamo_graphs() -> int:
    """The graphs torch.compile (dynamo) has captured in this process (``torch._dynamo.reset`` keeps the count)."""
    from torch._dynamo.utils import counters

    return int(counters["stats"]["unique_graphs"])


class RecordLosses(BaseCallback):
    """The actor's losses, and the loss ``train_step`` calls and the graphs compiled while ``learn`` runs."""

    def __init__(self) -> None:
        super().__init__()
        self.losses: list[float] = []
        self.loss_fn = None
        self.graphs_at_start = 0

    def _on_training_start(self) -> None:
        # After the critic's pretraining: graphs compiled from here on are the actor's.
        self.loss_fn = self.model._compiled_actor_loss
        self.graphs_at_start = dynamo_graphs()

    def _on_step(self) -> bool:
        self.losses.append(float(self.locals["logs"]["actor_loss"]))
        return True


def train(compile: bool, steps: int, **kwargs) -> tuple[VADT, RecordLosses]:
    model = VADT(dataset=DATASET, compile=compile, **SMALL)
    record = RecordLosses()
    model.learn(steps, callback=[record, *kwargs.pop("callbacks", [])], **kwargs)
    return model, record


@pytest.mark.parametrize("algorithm", [VADT, DT, IQL])
@pytest.mark.parametrize("value", ["yes", 1.0, None])
def test_compile_is_checked_when_the_model_is_built(algorithm, value):
    with pytest.raises(ValueError, match=r"compile must be True, False or 'auto', got"):
        algorithm(dataset=DATASET, compile=value)


def test_compile_auto_compiles_only_long_runs_and_the_log_says_what_was_chosen(pendulum_dataset, capsys):
    assert not compile_enabled("auto", COMPILE_AUTO_MIN_STEPS - 1) and compile_enabled("auto", COMPILE_AUTO_MIN_STEPS)
    assert compile_enabled(True, 1) and not compile_enabled(False, 10**9)
    model = VADT(dataset=DATASET, bf16="auto", verbose=1, compile="auto", **SMALL)
    record = RecordLosses()
    model.learn(5, callback=record)
    printed = capsys.readouterr().out
    assert "compile='auto': the 5-step run runs eagerly (too short for the compile to pay)" in printed
    chosen, why = bf16_choice("cpu")
    assert chosen is model.bf16_enabled and why in printed
    assert ("bf16='auto' chose bf16" in why) is chosen and "this CPU has" in why
    # While the 5 steps ran, train_step called the eager loss.
    assert record.loss_fn is None and len(record.losses) == 5


@pytest.mark.slow
def test_the_compiled_actor_step_gives_the_eager_losses_and_resumes_exactly(pendulum_dataset, tmp_path):
    graphs = dynamo_graphs()
    _, eager_run = train(False, STEPS)
    assert eager_run.loss_fn is None and dynamo_graphs() == graphs
    checkpoints = CheckpointCallback(save_freq=STEPS // 2, save_path=str(tmp_path), name_prefix="model")
    model, compiled_run = train(True, STEPS, callbacks=[checkpoints])
    # torch.compile ran: the loss train_step called wraps actor_loss, and the actor's graph was captured.
    assert getattr(compiled_run.loss_fn, "_torchdynamo_orig_callable", None) is actor_loss
    assert dynamo_graphs() > compiled_run.graphs_at_start
    assert model._compiled_actor_loss is None  # the compiled loss lives for one learn
    eager, compiled = eager_run.losses, compiled_run.losses
    np.testing.assert_allclose(compiled, eager, rtol=1e-4, atol=1e-7)
    assert eager[0] != eager[-1]
    # A checkpoint taken while the compiled step runs loads, and goes on compiled to the weights of one run.
    resumed = VADT.load(tmp_path / f"model_{STEPS // 2}_steps.zip", dataset=DATASET)
    assert resumed.compile is True
    resumed.learn(STEPS // 2, reset_num_timesteps=False)
    for key, value in model.policy.state_dict().items():
        assert th.equal(resumed.policy.state_dict()[key], value), key


def iql_batch(rng: th.Generator) -> TransitionBatch:
    b = 64
    rnd = lambda *shape: th.randn(*shape, generator=rng)  # noqa: E731
    return TransitionBatch(rnd(b, 5), rnd(b, 2).tanh(), rnd(b), rnd(b, 5), (th.rand(b, generator=rng) < 0.05).float())


def hiql_batch(rng: th.Generator) -> GoalBatch:
    b = 64
    rnd = lambda *shape: th.randn(*shape, generator=rng)  # noqa: E731
    success = (th.rand(b, generator=rng) < 0.1).float()
    return GoalBatch(rnd(b, 4), rnd(b, 4), rnd(b, 2), success - 1, 1 - success, rnd(b, 4), rnd(b, 4), rnd(b, 2))


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["iql", "hiql"])
def test_the_compiled_critic_steps_give_the_eager_losses(kind):
    def run(compiled: bool) -> dict[str, list[float]]:
        th.manual_seed(0)
        if kind == "iql":
            critic, make = IQLCritic(5, 2, [32, 32]), iql_batch
        else:
            critic, make = HIQLCritic(4, 2, 4, [32, 32], learning_rate=1e-3), hiql_batch
        critic.set_compiled(compiled)
        rng, logs = th.Generator().manual_seed(1), {}
        for _ in range(STEPS):
            for key, value in critic.train_step(make(rng)).items():
                logs.setdefault(key, []).append(float(value))
        return logs

    th._dynamo.reset()  # the losses compile here, not from a cache of an earlier test
    graphs = dynamo_graphs()
    eager = run(False)
    assert dynamo_graphs() == graphs
    compiled = run(True)
    assert dynamo_graphs() >= graphs + 2  # torch.compile ran: the value's and the Q (or high-level) loss, a graph each
    for key in eager:
        np.testing.assert_allclose(compiled[key], eager[key], rtol=1e-4, atol=1e-6, err_msg=key)
