"""The low-level policy: a small causal transformer over ``[prompt ; state]`` and action tokens."""

from __future__ import annotations

import numpy as np
import torch as th
import torch.nn.functional as F
from torch import nn

from sb3_adt.common.validation import check_int, check_range


class CausalSelfAttention(nn.Module):
    def __init__(self, d_model: int, n_heads: int, dropout: float) -> None:
        super().__init__()
        self.n_heads = n_heads
        self.qkv = nn.Linear(d_model, 3 * d_model)
        self.proj = nn.Linear(d_model, d_model)
        self.attn_dropout = dropout
        self.resid_dropout = nn.Dropout(dropout)

    def forward(self, x: th.Tensor, query_pos: th.Tensor | None = None) -> th.Tensor:
        """
        :param x: (B, T, d), already layer-normalized
        :param query_pos: token positions whose outputs are needed, (Q,) or (B, Q) long; None: every token. Each
            attends to itself and the tokens before it, as in the full causal pass.
        :return: (B, T, d), or (B, Q, d) with ``query_pos``
        """
        b, t, d = x.shape
        heads = (self.n_heads, d // self.n_heads)
        dropout_p = self.attn_dropout if self.training else 0.0
        if query_pos is None:
            q, k, v = self.qkv(x).view(b, t, 3, *heads).permute(2, 0, 3, 1, 4)
            # SDPA with is_causal is several times faster on CPU than nn.TransformerEncoder at these shapes.
            y = F.scaled_dot_product_attention(q, k, v, is_causal=True, dropout_p=dropout_p)
        else:
            # Keys and values of every token, queries of the selected ones: the same rows of the same weights.
            k, v = F.linear(x, self.qkv.weight[d:], self.qkv.bias[d:]).view(b, t, 2, *heads).permute(2, 0, 3, 1, 4)
            rows = gather_tokens(x, query_pos)
            q = F.linear(rows, self.qkv.weight[:d], self.qkv.bias[:d]).view(b, -1, *heads).transpose(1, 2)
            mask = th.arange(t, device=x.device) <= query_pos[..., None]
            y = F.scaled_dot_product_attention(q, k, v, attn_mask=mask.unsqueeze(-3), dropout_p=dropout_p)
        return self.resid_dropout(self.proj(y.transpose(1, 2).reshape(b, -1, d)))


def gather_tokens(x: th.Tensor, pos: th.Tensor) -> th.Tensor:
    """The tokens of ``x`` (B, T, d) at positions ``pos`` (Q,) or (B, Q): (B, Q, d)."""
    if pos.dim() == 1:
        return x[:, pos]
    return x.gather(1, pos[..., None].expand(-1, -1, x.shape[-1]))


class Block(nn.Module):
    """Pre-LayerNorm transformer block."""

    def __init__(self, d_model: int, n_heads: int, dropout: float) -> None:
        super().__init__()
        self.ln1 = nn.LayerNorm(d_model)
        self.attn = CausalSelfAttention(d_model, n_heads, dropout)
        self.ln2 = nn.LayerNorm(d_model)
        self.mlp = nn.Sequential(
            nn.Linear(d_model, 4 * d_model), nn.GELU(), nn.Linear(4 * d_model, d_model), nn.Dropout(dropout)
        )

    def forward(self, x: th.Tensor, query_pos: th.Tensor | None = None) -> th.Tensor:
        """
        :param x: (B, T, d)
        :param query_pos: token positions whose outputs are needed (see :class:`CausalSelfAttention`)
        :return: (B, T, d), or (B, Q, d) with ``query_pos``
        """
        rows = x if query_pos is None else gather_tokens(x, query_pos)
        rows = rows + self.attn(self.ln1(x), query_pos)
        return rows + self.mlp(self.ln2(rows))


class CausalTransformer(nn.Module):
    """
    Causal transformer acting on the trajectory ``(p_0, s_0, a_0, p_1, s_1, a_1, ...)``.

    With ``tokens_per_step=2`` (the paper's choice) each timestep is two tokens, ``Linear([p_t ; s_t])`` and
    ``Linear(a_t)``; with 3 the prompt gets a token of its own (the DT tokenization, an ablation). Each token adds
    a learned timestep embedding. The action ``a_t`` is read from the token holding ``s_t``, through ``tanh``.
    With ``embedding_norm`` the tokens are layer-normalized before the first block, as in DT, CORL's DT and the
    ADT authors' code: a prompt on a raw scale (a value in [-100, 0], a return of several thousands) otherwise
    enters the residual stream with that scale.

    :param state_dim: dimension of s_t
    :param prompt_dim: dimension of p_t (0 for no prompt)
    :param action_dim: dimension of a_t
    :param d_model: embedding dimension
    :param n_layers: number of blocks
    :param n_heads: attention heads
    :param context_len: K, the maximum number of timesteps attended to
    :param max_timestep: size of the timestep embedding table (larger timesteps are clamped)
    :param dropout: embedding, attention and residual dropout
    :param tokens_per_step: 2 (``[prompt ; state]``, action) or 3 (prompt, state, action)
    :param embedding_norm: LayerNorm on the token embeddings (False: the models of sb3_adt 0.1.0)
    :param context_actions: whether the action tokens carry the past actions. False keeps the token layout but
        embeds zeros (and the timestep) in their place, so that the context holds prompts and states only: in
        training the past actions are the data's (noisy) actions, at prediction the policy's own, and a model
        that leans on them copies its own past (measured on G-ADT, see its ``context_len``)
    :param timestep_embedding: whether each token adds the learned embedding of its episode timestep. False leaves
        the tokens without time (causal attention still orders them): on data whose timesteps tell its behaviour
        policies apart (a replay buffer's early, short episodes), the embedding lets the policy act by the clock
    :param stochastic: a second head, the log standard deviation of a tanh-squashed Gaussian whose mean is the
        action head's (Online DT's policy, :meth:`distribution`); the deterministic action stays ``tanh(mean)``
    """

    #: The bounds of the stochastic head's log standard deviation (Online DT's).
    LOG_STD_BOUNDS = (-5.0, 2.0)

    def __init__(
        self,
        state_dim: int,
        prompt_dim: int,
        action_dim: int,
        d_model: int = 128,
        n_layers: int = 3,
        n_heads: int = 1,
        context_len: int = 20,
        max_timestep: int = 1000,
        dropout: float = 0.1,
        tokens_per_step: int = 2,
        embedding_norm: bool = True,
        context_actions: bool = True,
        timestep_embedding: bool = True,
        stochastic: bool = False,
    ) -> None:
        super().__init__()
        check_int("state_dim", state_dim, 1)
        check_int("prompt_dim", prompt_dim, 0)
        check_int("action_dim", action_dim, 1)
        check_int("d_model", d_model, 1)
        check_int("n_layers", n_layers, 1)
        check_int("n_heads", n_heads, 1)
        if d_model % n_heads:
            raise ValueError(
                f"d_model must be divisible by n_heads, got d_model={d_model} and n_heads={n_heads} "
                f"(e.g. d_model={n_heads * max(1, round(d_model / n_heads))})"
            )
        check_int("context_len", context_len, 1)
        check_int("max_timestep", max_timestep, 1)
        check_range("dropout", dropout, 0.0, 1.0, high_open=True)
        if tokens_per_step not in (2, 3):
            raise ValueError(f"tokens_per_step must be 2 or 3, got {tokens_per_step}")
        if tokens_per_step == 3 and prompt_dim == 0:
            raise ValueError("tokens_per_step=3 needs a prompt (prompt_dim > 0)")
        self.state_dim, self.prompt_dim, self.action_dim = state_dim, prompt_dim, action_dim
        self.context_len, self.max_timestep, self.tokens_per_step = context_len, max_timestep, tokens_per_step
        self.context_actions = context_actions
        if tokens_per_step == 2:
            self.embed_state = nn.Linear(prompt_dim + state_dim, d_model)
        else:
            self.embed_prompt = nn.Linear(prompt_dim, d_model)
            self.embed_state = nn.Linear(state_dim, d_model)
        self.embed_action = nn.Linear(action_dim, d_model)
        self.embed_timestep = nn.Embedding(max_timestep, d_model) if timestep_embedding else None
        self.embed_ln = nn.LayerNorm(d_model) if embedding_norm else nn.Identity()
        self.drop = nn.Dropout(dropout)
        self.blocks = nn.Sequential(*[Block(d_model, n_heads, dropout) for _ in range(n_layers)])
        self.ln_f = nn.LayerNorm(d_model)
        self.action_head = nn.Linear(d_model, action_dim)
        self.stochastic = stochastic
        self.log_std_head = nn.Linear(d_model, action_dim) if stochastic else None
        self.apply(self._init_weights)

    @staticmethod
    def _init_weights(module: nn.Module) -> None:
        if isinstance(module, (nn.Linear, nn.Embedding)):
            nn.init.normal_(module.weight, mean=0.0, std=0.02)
            if isinstance(module, nn.Linear) and module.bias is not None:
                nn.init.zeros_(module.bias)

    def embed(self, prompts: th.Tensor, states: th.Tensor, actions: th.Tensor, timesteps: th.Tensor) -> th.Tensor:
        """
        The interleaved token sequence, layer-normalized with ``embedding_norm``, before dropout.

        :return: (B, T * tokens_per_step, d)
        """
        b, t = states.shape[:2]
        if self.embed_timestep is None:
            time = th.zeros((), dtype=states.dtype, device=states.device)
        else:
            time = self.embed_timestep(timesteps.clamp(0, self.max_timestep - 1))
        if self.tokens_per_step == 2:
            tokens = [self.embed_state(th.cat([prompts, states], dim=-1)) + time]
        else:
            tokens = [self.embed_prompt(prompts) + time, self.embed_state(states) + time]
        tokens.append(self.embed_action(actions if self.context_actions else th.zeros_like(actions)) + time)
        # Interleave per timestep: (B, T, n, d) -> (B, T * n, d).
        return self.embed_ln(th.stack(tokens, dim=2).reshape(b, t * self.tokens_per_step, -1))

    def forward(self, prompts: th.Tensor, states: th.Tensor, actions: th.Tensor, timesteps: th.Tensor) -> th.Tensor:
        """
        :param prompts: (B, T, prompt_dim)
        :param states: (B, T, state_dim)
        :param actions: (B, T, action_dim); a_t is never seen by the prediction of a_t
        :param timesteps: (B, T) long
        :return: predicted actions in [-1, 1], (B, T, action_dim)
        """
        return th.tanh(self.action_head(self._state_features(prompts, states, actions, timesteps)))

    def _state_features(
        self, prompts: th.Tensor, states: th.Tensor, actions: th.Tensor, timesteps: th.Tensor
    ) -> th.Tensor:
        n = self.tokens_per_step
        x = self.drop(self.embed(prompts, states, actions, timesteps))
        *blocks, last = self.blocks
        for block in blocks:
            x = block(x)
        # Actions are read from the state tokens only, so the last block computes its queries, attention and MLP
        # for those (keys and values for every token): about 14% fewer multiply-adds, the same outputs.
        state_pos = th.arange(n - 2, x.shape[1], n, device=x.device)
        return self.ln_f(last(x, state_pos))

    def _log_std(self, features: th.Tensor) -> th.Tensor:
        assert self.log_std_head is not None
        low, high = self.LOG_STD_BOUNDS
        return low + 0.5 * (high - low) * (th.tanh(self.log_std_head(features)) + 1.0)

    def distribution(
        self, prompts: th.Tensor, states: th.Tensor, actions: th.Tensor, timesteps: th.Tensor
    ) -> tuple[th.Tensor, th.Tensor]:
        """
        The stochastic policy at every state token: the mean and the log standard deviation (bounded smoothly to
        :attr:`LOG_STD_BOUNDS`) of the Gaussian whose samples, through ``tanh``, are the actions. Needs
        ``stochastic``.

        :return: mean and log standard deviation before the squashing, each (B, T, action_dim)
        """
        if self.log_std_head is None:
            raise RuntimeError("distribution() needs a stochastic transformer (CausalTransformer(stochastic=True)).")
        features = self._state_features(prompts, states, actions, timesteps)
        return self.action_head(features), self._log_std(features)

    def predict_last(
        self,
        prompts: th.Tensor,
        states: th.Tensor,
        actions: th.Tensor,
        timesteps: th.Tensor,
        positions: np.ndarray,
        noise: th.Tensor | None = None,
    ) -> th.Tensor:
        """
        Inference fast path: the action of row ``i`` at window position ``positions[i]``, the same action as
        ``forward(prompts, states, actions, timesteps)[i, positions[i]]`` in eval mode (up to float rounding).

        It computes less: the tokens after the newest state token (the action token of that step, and the right
        padding of the rows) cannot reach it through causal attention, so the window is cut there; the last block
        computes keys and values for every token but its query, attention output and MLP for the state token at
        ``positions`` only (as :meth:`forward` does for all the state tokens). Call it in eval mode under
        ``th.inference_mode()`` (or ``th.no_grad()``).

        :param prompts: (B, T, prompt_dim)
        :param states: (B, T, state_dim)
        :param actions: (B, T, action_dim)
        :param timesteps: (B, T) long
        :param positions: (B,) host integers in ``[0, T)``; on the host so that cutting the window needs no device sync
        :param noise: (B, action_dim) standard normal draws: the action is then a sample of the stochastic policy,
            ``tanh(mean + std * noise)`` (None: ``tanh(mean)``)
        :return: predicted actions in [-1, 1], (B, action_dim)
        """
        if self.training:
            raise RuntimeError("predict_last is the inference path: call .eval() first (dropout is not applied).")
        positions = np.asarray(positions)
        t = int(positions.max()) + 1
        at = th.as_tensor(positions, device=states.device)
        return self.predict_at(prompts[:, :t], states[:, :t], actions[:, :t], timesteps[:, :t], at, noise)

    def predict_at(
        self,
        prompts: th.Tensor,
        states: th.Tensor,
        actions: th.Tensor,
        timesteps: th.Tensor,
        positions: th.Tensor,
        noise: th.Tensor | None = None,
    ) -> th.Tensor:
        """
        :meth:`predict_last` with ``positions`` a tensor and the whole window kept: no shape depends on a value,
        so that it traces into a fixed graph (the ONNX export). The tokens after a row's state token are masked
        by causal attention, so the action is the same as with the window cut.

        :param positions: (B,) long tensor of window positions in ``[0, T)``
        :param noise: see :meth:`predict_last`
        :return: predicted actions in [-1, 1], (B, action_dim)
        """
        n = self.tokens_per_step
        x = self.embed(prompts, states, actions, timesteps)[:, : n * states.shape[1] - 1]
        *blocks, last = self.blocks
        for block in blocks:
            x = block(x)
        query = (n * positions + n - 2)[:, None]
        features = self.ln_f(last(x, query)[:, 0])
        mean = self.action_head(features)
        if noise is not None:
            if self.log_std_head is None:
                raise RuntimeError("Sampled actions need a stochastic transformer (CausalTransformer(stochastic=True))")
            mean = mean + self._log_std(features).exp() * noise
        return th.tanh(mean)
