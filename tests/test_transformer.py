import numpy as np
import pytest
import torch as th

from sb3_adt.common.transformer import CausalTransformer


@pytest.mark.parametrize("tokens_per_step", [2, 3])
def test_later_tokens_never_change_earlier_actions(tokens_per_step):
    th.manual_seed(0)
    model = CausalTransformer(state_dim=3, prompt_dim=1, action_dim=2, d_model=32, n_layers=2, context_len=6,
                              max_timestep=50, dropout=0.0, tokens_per_step=tokens_per_step).eval()  # fmt: skip
    prompts, states, actions = th.randn(4, 6, 1), th.randn(4, 6, 3), th.rand(4, 6, 2) * 2 - 1
    timesteps = th.arange(6).repeat(4, 1)
    out = model(prompts, states, actions, timesteps)
    assert out.shape == (4, 6, 2) and out.abs().max() <= 1.0
    t = 3
    changed = model(prompts, states.clone().index_fill_(1, th.tensor([t]), 5.0),
                    actions.clone().index_fill_(1, th.tensor([t]), 0.7), timesteps)  # fmt: skip
    th.testing.assert_close(changed[:, :t], out[:, :t])
    assert not th.allclose(changed[:, t], out[:, t])
    # The action a_t itself is not an input of the prediction of a_t.
    only_action = model(prompts, states, actions.clone().index_fill_(1, th.tensor([t]), -0.3), timesteps)
    th.testing.assert_close(only_action[:, : t + 1], out[:, : t + 1])
    assert not th.allclose(only_action[:, t + 1], out[:, t + 1])


def test_bad_tokenization_is_refused():
    with pytest.raises(ValueError, match="tokens_per_step"):
        CausalTransformer(3, 1, 2, tokens_per_step=4)
    with pytest.raises(ValueError, match="needs a prompt"):
        CausalTransformer(3, 0, 2, tokens_per_step=3)


@pytest.mark.parametrize("tokens_per_step", [2, 3])
def test_state_token_queries_equal_the_full_causal_pass(tokens_per_step):
    """The last block computes only the state tokens' outputs; they must equal those of the full causal pass."""
    th.manual_seed(1)
    model = CausalTransformer(state_dim=3, prompt_dim=1, action_dim=2, d_model=32, n_layers=3, n_heads=2,
                              context_len=5, max_timestep=50, dropout=0.0, tokens_per_step=tokens_per_step)  # fmt: skip
    prompts, states, actions = th.randn(3, 5, 1), th.randn(3, 5, 3), th.rand(3, 5, 2) * 2 - 1
    timesteps = th.arange(5).repeat(3, 1)
    x = model.embed(prompts, states, actions, timesteps)
    for block in model.blocks:
        x = block(x)
    full = th.tanh(model.action_head(model.ln_f(x)))[:, tokens_per_step - 2 :: tokens_per_step]
    out = model(prompts, states, actions, timesteps)
    th.testing.assert_close(out, full)
    # Gradients reach every weight of the last block through the state tokens alone.
    out.sum().backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in model.blocks[-1].parameters())


@pytest.mark.parametrize("context_actions", [True, False])
def test_context_actions_off_means_the_past_actions_are_not_seen(context_actions):
    th.manual_seed(0)
    model = CausalTransformer(state_dim=3, prompt_dim=1, action_dim=2, d_model=16, n_layers=2, context_len=6,
                              context_actions=context_actions).eval()  # fmt: skip
    prompts, states, timesteps = th.randn(4, 6, 1), th.randn(4, 6, 3), th.arange(6).repeat(4, 1)
    actions, other = th.rand(4, 6, 2) * 2 - 1, th.rand(4, 6, 2) * 2 - 1
    with th.no_grad():
        a, b = model(prompts, states, actions, timesteps), model(prompts, states, other, timesteps)
        positions = np.full(4, 5)
        c = model.predict_last(prompts, states, actions, timesteps, positions)
        d = model.predict_last(prompts, states, other, timesteps, positions)
    # The first step has no past action either way; later steps see them only with context_actions.
    th.testing.assert_close(a[:, 0], b[:, 0])
    assert th.equal(a, b) is not context_actions and th.equal(c, d) is not context_actions
    th.testing.assert_close(c, a[:, 5])


@pytest.mark.parametrize("timestep_embedding", [True, False])
def test_timestep_embedding_off_means_the_clock_is_not_seen(timestep_embedding, tmp_path):
    th.manual_seed(0)
    model = CausalTransformer(state_dim=3, prompt_dim=1, action_dim=2, d_model=16, n_layers=2, context_len=6,
                              timestep_embedding=timestep_embedding).eval()  # fmt: skip
    prompts, states, actions = th.randn(4, 6, 1), th.randn(4, 6, 3), th.rand(4, 6, 2) * 2 - 1
    early, late = th.arange(6).repeat(4, 1), th.arange(300, 306).repeat(4, 1)
    with th.no_grad():
        a, b = model(prompts, states, actions, early), model(prompts, states, actions, late)
        positions = np.full(4, 5)
        c = model.predict_last(prompts, states, actions, late, positions)
    assert th.equal(a, b) is not timestep_embedding
    th.testing.assert_close(c, b[:, 5])
    assert any("embed_timestep" in name for name, _ in model.named_parameters()) is timestep_embedding


def test_a_model_without_timestep_embedding_saves_loads_and_exports_as_one(tmp_path, pendulum_dataset):
    from sb3_adt import VADT

    model = VADT(dataset=pendulum_dataset, critic_steps=20, context_len=4, batch_size=8, seed=0,
                 policy_kwargs=dict(d_model=16, n_layers=1, timestep_embedding=False)).learn(5)  # fmt: skip
    model.save(tmp_path / "m.zip")
    loaded = VADT.load(tmp_path / "m.zip")
    assert loaded.policy.transformer.embed_timestep is None
    obs = np.zeros((1, 3), dtype=np.float32)
    a, _ = model.predict(obs, episode_start=np.ones(1, dtype=bool), deterministic=True)
    b, _ = loaded.predict(obs, episode_start=np.ones(1, dtype=bool), deterministic=True)
    np.testing.assert_array_equal(a, b)
    pytest.importorskip("onnxruntime")
    from sb3_adt.onnx import OnnxPolicy

    onnx = OnnxPolicy(loaded.export_onnx(tmp_path / "m.onnx"))
    c, _ = onnx.predict(obs, episode_start=np.ones(1, dtype=bool), deterministic=True)
    np.testing.assert_allclose(c, b, atol=1e-5)


def test_steps_past_the_data_are_clamped_onto_a_row_the_data_trains(pendulum_dataset):
    # The table has one row per timestep of the data; a later evaluation step reads the last of them, and that
    # row gets a gradient from the segments that reach the longest episode's end (an extra row would get none).
    from sb3_adt import DT
    from sb3_adt.common.datasets import OfflineData

    data = OfflineData.from_minari(pendulum_dataset)
    model = DT(dataset=data, context_len=4, batch_size=256, seed=0, segment_anchor="end",
               policy_kwargs=dict(d_model=16, n_layers=1)).learn(1)  # fmt: skip
    table = model.policy.transformer.embed_timestep.weight
    assert table.shape[0] == int(data.timesteps.max()) + 1 == int(data.episode_lengths.max())
    # One step on segments that end at each episode's last step: the clamped row must receive a gradient.
    sampler = model._segment_sampler
    batch = sampler.sample(2048)
    last = int(data.timesteps.max())
    assert (batch.timesteps == last).any()
    model.policy.optimizer.zero_grad()
    pred = model.policy.transformer(batch.prompts, batch.states, batch.actions, batch.timesteps)
    (pred - batch.actions).pow(2).mul(batch.masks[..., None]).sum().backward()
    assert last == model.policy.transformer.max_timestep - 1
    assert float(table.grad[last].abs().sum()) > 0
    # A step past the table (a longer evaluation episode) reads that row: the same tokens, and no index error.
    transformer = model.policy.transformer.eval()
    inputs = (batch.prompts[:4], batch.states[:4], batch.actions[:4])
    past = transformer.embed(*inputs, th.full_like(batch.timesteps[:4], last + 50))
    assert th.equal(past, transformer.embed(*inputs, th.full_like(batch.timesteps[:4], last)))
    assert not th.equal(past, transformer.embed(*inputs, th.full_like(batch.timesteps[:4], last - 1)))
