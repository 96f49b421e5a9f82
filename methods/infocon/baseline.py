"""The public InfoCon training step, re-stated for timing only (`bench perf infocon`'s baseline).

NOT our model and never used to fit or label: a re-statement of one main-phase ("goal" mode)
training step of the public code (github.com/zrllrz/InfoCon, `src/infocon.py`
`AutoCoT.training_step`, `src/module/GPT.py`, `src/module/VQ.py` `VQClassifierNNTime`,
`src/module/module_util.py`, `src/util.py` `get_loss`) at its `train.sh` settings (PickCube:
n_embd 128, 8 heads, key/rec/future/action layers 4/4/2/1, 10 concepts, EMA 0.9 averaged, KT
0.1, spherical time embedding at rate 1.2, learnable radius, hyper-network `egpthn` with 2 state
layers, coe_cluster 1e-3, coe_rec 0.1, AdamW lr 1e-4, weight decay 1e-3, betas (0.9, 0.95)).

Its ops run in its order, with its losses as it computes them: separate q/k/v projections and an
explicit masked softmax attention; the per-token hyper-network weights materialised
((B, T, n_embd·(n_embd+1)) for the action head's reward and again for the round-robin concept's
reward); the position table repeated over the batch before the gather; the future-state index
built by a loop of concatenations; the EMA and count masks as (K, B·T) comparisons. Module and
parameter names are the public ones, so a state dict of the public model loads into it: checked
against the fetched snapshot (commit ff9bd04, imported with einops and Lightning stubbed, on CPU),
the public model and this one, loaded with the same weights, gave bit-identical losses and weights
over two steps at batch 4. Left out, as a step run
without a Lightning Trainer: logging (`self.log`, `statistic_indices` every 10 steps), the
learning-rate scheduler's step, and the second optimizer (built by the public code, never
stepped). `get_loss` builds its mask on the batch's device instead of calling `.cuda()`.

It is not vendored: written from a reading of the public code, nothing copied but its
computation, so the public repository (Lightning, einops, CUDA paths) is not needed to time it.
"""

from __future__ import annotations

import math

import torch
import torch.nn as nn
import torch.nn.functional as F


class _Cfg:
    """The public `RootConfig` fields this step reads."""

    def __init__(self, n_layer: int, block_size: int, max_timestep: int, attn_type: str):
        self.n_embd, self.n_head, self.n_layer = 128, 8, n_layer
        self.block_size, self.max_timestep, self.attn_type = block_size, max_timestep, attn_type
        self.attn_pdrop = self.resid_pdrop = self.embd_pdrop = 0.0


class MLP(nn.Module):
    """module_util.MLP: Linear/ReLU layers, no activation after the last."""

    def __init__(self, n_in: int, n_out: int, hidden_dims: list[int]):
        super().__init__()
        dims, layers = [n_in, *hidden_dims, n_out], []
        for i, j in zip(dims[:-1], dims[1:], strict=True):
            layers += [nn.Linear(i, j), nn.ReLU()]
        self.net = nn.Sequential(*layers[:-1])

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)


class GELU(nn.Module):
    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.gelu(x)


class CausalSelfAttention(nn.Module):
    mask: torch.Tensor

    def __init__(self, c: _Cfg):
        super().__init__()
        C = c.n_embd
        self.key, self.query, self.value = nn.Linear(C, C), nn.Linear(C, C), nn.Linear(C, C)
        self.attn_drop, self.resid_drop = nn.Dropout(c.attn_pdrop), nn.Dropout(c.resid_pdrop)
        self.proj = nn.Linear(C, C)
        n = c.block_size * {"w_key": 3, "wo_key": 2}.get(c.attn_type, 1)
        self.register_buffer("mask", torch.tril(torch.ones(n, n)).view(1, 1, n, n))
        self.n_head = c.n_head

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        B, T, C = x.size()
        k = self.key(x).view(B, T, self.n_head, C // self.n_head).transpose(1, 2)  # (B, nh, T, hs)
        q = self.query(x).view(B, T, self.n_head, C // self.n_head).transpose(1, 2)
        v = self.value(x).view(B, T, self.n_head, C // self.n_head).transpose(1, 2)
        att = (q @ k.transpose(-2, -1)) * (1.0 / math.sqrt(k.size(-1)))  # (B, nh, T, T)
        att = att.masked_fill(self.mask[:, :, :T, :T] == 0, float("-inf"))
        att = self.attn_drop(F.softmax(att, dim=-1))
        y = (att @ v).transpose(1, 2).contiguous().view(B, T, C)  # (B, T, C)
        return self.resid_drop(self.proj(y))


class Block(nn.Module):
    def __init__(self, c: _Cfg):
        super().__init__()
        self.ln1, self.ln2 = nn.LayerNorm(c.n_embd), nn.LayerNorm(c.n_embd)
        self.attn = CausalSelfAttention(c)
        self.mlp = nn.Sequential(
            nn.Linear(c.n_embd, 4 * c.n_embd),
            GELU(),
            nn.Linear(4 * c.n_embd, c.n_embd),
            nn.Dropout(c.resid_pdrop),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x + self.attn(self.ln1(x))
        return x + self.mlp(self.ln2(x))


class BlockLayers(nn.Module):
    def __init__(self, c: _Cfg):
        super().__init__()
        self.block_list = nn.ModuleList(Block(c) for _ in range(c.n_layer))

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, list[torch.Tensor]]:
        out = []
        for block in self.block_list:
            x = block(x)
            out.append(x)
        return x, out


def _init_weights(module: nn.Module) -> None:
    if isinstance(module, (nn.Linear, nn.Embedding)):
        module.weight.data.normal_(mean=0.0, std=0.02)
        if isinstance(module, nn.Linear) and module.bias is not None:
            module.bias.data.zero_()
    elif isinstance(module, nn.LayerNorm):
        module.bias.data.zero_()
        module.weight.data.fill_(1.0)


class _PosNet(nn.Module):
    """The public nets' Decision-Transformer position embedding (table repeated over B)."""

    local_pos_emb: nn.Parameter
    global_pos_emb: nn.Parameter

    def pos(self, timesteps: torch.Tensor, B: int, T: int, m: int) -> torch.Tensor:
        C = self.local_pos_emb.shape[-1]
        g = torch.repeat_interleave(self.global_pos_emb, B, dim=0)  # (B, max_timestep, C)
        idx = torch.repeat_interleave(timesteps[:, None], C, dim=-1)  # (B, 1, C)
        g = torch.gather(g, 1, idx.long())  # (B, 1, C)
        return g + torch.repeat_interleave(self.local_pos_emb[:, :T, :], m, dim=1)  # (B, m·T, C)


class KeyNet(_PosNet):
    def __init__(self, c: _Cfg, state_dim: int, action_dim: int, key_dim: int):
        super().__init__()
        C = c.n_embd
        self.local_pos_emb = nn.Parameter(torch.zeros(1, c.block_size, C))
        self.global_pos_emb = nn.Parameter(torch.zeros(1, c.max_timestep, C))
        self.state_encoder = MLP(state_dim, C, [256])
        self.action_encoder = MLP(action_dim, C, [256])
        self.drop = nn.Dropout(c.embd_pdrop)
        self.blocks = BlockLayers(c)
        self.ln = nn.LayerNorm(C)
        self.key_predictor = MLP(C, key_dim, [256])
        self.state_predictor = MLP(C, state_dim, [256, 256])
        self.apply(_init_weights)

    def forward(self, states, timesteps, actions):  # type: ignore[no-untyped-def]
        B, T = states.shape[:2]
        tok = torch.zeros([B, T * 2, self.local_pos_emb.shape[-1]], dtype=torch.float32)
        tok[:, : (T * 2) : 2, :] = self.state_encoder(states)
        tok[:, 1 : (T * 2 - 1) : 2, :] = self.action_encoder(actions[:, : (T - 1)])
        x, _ = self.blocks(self.drop(tok + self.pos(timesteps, B, T, 2)))
        x = self.ln(x)
        key_soft = self.key_predictor(x[:, 0 : (2 * T) : 2, :])  # (B, T, key_dim)
        state_trans = self.state_predictor(x[:, 1 : (2 * T - 2) : 2, :])  # (B, T-1, S)
        return key_soft, state_trans


class RecNet(nn.Module):
    def __init__(self, c: _Cfg, state_dim: int, key_dim: int):
        super().__init__()
        self.key_encoder = MLP(key_dim, c.n_embd, [256])
        self.drop = nn.Dropout(c.embd_pdrop)
        self.blocks = BlockLayers(c)
        self.ln = nn.LayerNorm(c.n_embd)
        self.state_predictor = MLP(c.n_embd, state_dim, [256, 256])
        self.apply(_init_weights)

    def forward(self, keys: torch.Tensor) -> torch.Tensor:
        x, _ = self.blocks(self.drop(self.key_encoder(keys)))
        return self.state_predictor(self.ln(x))  # (B, T, S)


class FutureNet(_PosNet):
    def __init__(self, c: _Cfg, state_dim: int, action_dim: int, key_dim: int):
        super().__init__()
        C = c.n_embd
        self.local_pos_emb = nn.Parameter(torch.zeros(1, c.block_size, C))
        self.global_pos_emb = nn.Parameter(torch.zeros(1, c.max_timestep, C))
        self.state_encoder = MLP(state_dim, C, [256])
        self.action_encoder = MLP(action_dim, C, [256])
        self.key_encoder = MLP(key_dim, C, [256])
        self.drop = nn.Dropout(c.embd_pdrop)
        self.blocks = BlockLayers(c)
        self.ln = nn.LayerNorm(C)
        self.state_predictor = MLP(C, state_dim, [256, 256])
        self.apply(_init_weights)

    def forward(self, states, timesteps, actions, keys):  # type: ignore[no-untyped-def]
        B, T = states.shape[:2]
        tok = torch.zeros([B, T * 3, self.local_pos_emb.shape[-1]], dtype=torch.float32)
        tok[:, 0 : (T * 3) : 3, :] = self.state_encoder(states)
        tok[:, 1 : (T * 3) : 3, :] = self.key_encoder(keys)
        tok[:, 2 : (T * 3 - 1) : 3, :] = self.action_encoder(actions[:, : (T - 1)])
        x, _ = self.blocks(self.drop(tok + self.pos(timesteps, B, T, 3)))
        return self.state_predictor(self.ln(x)[:, 1 : (T * 3) : 3, :])  # (B, T, S)


class ExplicitSAHNGPT(_PosNet):
    """The public `egpthn` sa_net with n_state_layer = 2 and no skip: C from a hyper-network
    whose per-token weights are materialised, π from the gradient token."""

    def __init__(self, c: _Cfg, state_dim: int, action_dim: int, key_dim: int, KT: float):
        super().__init__()
        C, L = c.n_embd, 2  # n_state_layer
        self.key_dim, self.KT, self.n_embd, self.n_state_layer = key_dim, KT, C, L
        self.state_encoder_0 = nn.Linear(state_dim, C)
        self.hn_0 = nn.ModuleList(nn.Linear(key_dim, L, bias=False) for _ in range(L - 1))
        self.hn_hidden_1 = nn.Linear(L, C * (C + 1), bias=False)
        self.hn_out_1 = nn.Linear(key_dim, C, bias=False)
        self.activation = nn.ReLU()
        self.local_pos_emb = nn.Parameter(torch.zeros(1, c.block_size, C))
        self.global_pos_emb = nn.Parameter(torch.zeros(1, c.max_timestep, C))
        self.state_encoder = MLP(state_dim, C, [256])
        self.state_grad_encoder = MLP(state_dim, C, [256])
        self.action_encoder = MLP(action_dim, C, [256])
        self.drop = nn.Dropout(c.embd_pdrop)
        self.blocks = BlockLayers(c)
        self.ln = nn.LayerNorm(C)
        self.action_predictor = MLP(C, action_dim, [256, 256])
        self.apply(_init_weights)

    def get_reward(self, states: torch.Tensor, keys: torch.Tensor) -> torch.Tensor:
        B, T, _ = states.shape
        C, kd = self.n_embd, self.key_dim
        x_hidden = self.state_encoder_0(states)  # (B, T, C)
        for i in range(self.n_state_layer - 1):
            params_i = self.hn_hidden_1(self.hn_0[i](keys[..., i * kd : (i + 1) * kd]))
            w_i = params_i[..., :(-C)].view(B, T, C, C)  # (B, T, C, C) per token
            x_hidden = params_i[..., (-C):] + (x_hidden.unsqueeze(2) @ w_i).squeeze(2)
            if i != self.n_state_layer - 2:
                x_hidden = self.activation(x_hidden)
        F.normalize(x_hidden, p=2.0, dim=-1)  # v_r_norm, returned and unused by the step
        mu_last = self.hn_out_1(keys[..., (-kd):])  # (B, T, C)
        return torch.sigmoid(F.cosine_similarity(mu_last, x_hidden, dim=-1) / self.KT)  # (B, T)

    def forward(self, states, timesteps, actions, keys):  # type: ignore[no-untyped-def]
        B, T = states.shape[:2]
        states.requires_grad = True
        r = self.get_reward(states, keys)
        g = torch.autograd.grad(r.sum(), states, retain_graph=True, create_graph=True)[0]
        tok = torch.zeros([B, T * 3, self.n_embd], dtype=torch.float32)
        tok[:, 0 : (T * 3) : 3, :] = self.state_encoder(states)
        tok[:, 1 : (T * 3) : 3, :] = self.state_grad_encoder(g)
        tok[:, 2 : (T * 3 - 1) : 3, :] = self.action_encoder(actions[:, : (T - 1)])
        x, _ = self.blocks(self.drop(tok + self.pos(timesteps, B, T, 3)))
        return self.action_predictor(self.ln(x)[:, 1 : (T * 3) : 3, :]), r


class TimeSphereEncoder(nn.Module):
    def __init__(self, rate: float):
        super().__init__()
        self.rate = rate * 2.0

    def forward(self, feature: torch.Tensor, unified_t: torch.Tensor) -> torch.Tensor:
        u = ((unified_t * 2.0) - 1.0) * torch.pi
        u = u.unsqueeze(-1)  # (..., 1)
        return torch.cat([torch.sin(u / self.rate), torch.cos(u / self.rate) * feature], dim=-1)

    def split_t_f(self, f: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        f_t = f[..., 0]
        t = (torch.arcsin(f_t) * self.rate / torch.pi + 1.0) / 2.0
        torch.logit(t, eps=1e-9)  # t_logit, computed by the public code and unused
        return t, f[..., 1:] / torch.sqrt(1.0 - f_t**2).unsqueeze(-1)


class VQClassifierNNTime(nn.Module):
    """The public codebook with use_r, use_ema, ema_ave and use_st_emb on."""

    arange: torch.Tensor
    t_base: torch.Tensor

    def __init__(self, key_dim: int, n_e: int, e_dim: int, e_split: int, KT: float, ema: float):
        super().__init__()
        self.key_dim, self.n_e, self.e_dim, self.e_split, self.KT = key_dim, n_e, e_dim, e_split, KT
        self.coe_ema, self.key_dim_t_emb = ema, key_dim + 1
        self.sm = nn.Softmax(dim=-1)
        self.r_keys = nn.Embedding(n_e, 1)
        nn.init.constant_(self.r_keys.weight, 0.999)
        self.r_activate = nn.Hardtanh(min_val=0.0, max_val=1.0)
        arange = torch.arange(n_e, dtype=torch.float32)
        self.register_buffer("t_base", (arange / n_e).unsqueeze(-1))
        self.t_emb = TimeSphereEncoder(rate=1.2)
        self.t_keys = nn.Embedding(n_e, 1)
        self.t_keys.weight.data = torch.rand(n_e, 1) / n_e + self.t_base
        self.keys = nn.Embedding(n_e, key_dim)
        self.keys.weight.data.uniform_(-1.0 / n_e, 1.0 / n_e)
        self.keys.weight.data = F.normalize(self.keys.weight.data, p=2.0, dim=-1)
        self.vparams = nn.Embedding(n_e, e_dim)
        self.vparams.weight.data.uniform_(-1.0 / n_e, 1.0 / n_e)
        self.register_buffer("arange", arange)
        self.register_buffer("not_same", 1.0 - torch.eye(n_e))
        self.register_buffer("mask_adj", (arange.view(-1, 1) - arange).abs() <= 1)

    def get_keys(self) -> torch.Tensor:
        keys_norm = F.normalize(self.keys.weight, p=2.0, dim=-1)
        return self.t_emb(keys_norm, self.t_keys.weight.squeeze(-1))  # (n_e, key_dim + 1)

    def get_r(self) -> torch.Tensor:
        return self.r_activate(self.r_keys.weight)  # (n_e, 1)

    def reset_oor_r(self) -> None:
        with torch.no_grad():
            m_999 = self.r_keys.weight.data > 0.999
            m_1 = self.r_keys.weight.data < 0.1
            self.r_keys.weight.data = torch.where(m_1, 0.1, self.r_keys.weight.data)
            self.r_keys.weight.data = torch.where(m_999, 0.999, self.r_keys.weight.data)

    def split_vparams_norm(self, v: torch.Tensor) -> torch.Tensor:
        n = self.e_dim // self.e_split
        parts = [
            F.normalize(v[..., i * n : (i + 1) * n], p=2.0, dim=-1) for i in range(self.e_split)
        ]
        return torch.cat(parts, dim=-1)

    def _sum_mask(self, idx: torch.Tensor, n: int) -> torch.Tensor:
        return self.arange.view(-1, 1).repeat(1, n) == idx.view(1, -1).repeat(self.n_e, 1)  # (K, n)

    def _scores(self, e: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        keys_norm = self.get_keys().detach() * self.get_r()  # (n_e, key_dim + 1)
        return e @ keys_norm.t(), keys_norm  # einsum('bd,dn->bn'), (B·T, n_e)

    def forward(self, key_soft: torch.Tensor, u_t: torch.Tensor):  # type: ignore[no-untyped-def]
        B, T = key_soft.shape[:2]
        key_soft = key_soft.contiguous()
        e = self.t_emb(F.normalize(key_soft, p=2.0, dim=-1), u_t).view(B * T, self.key_dim_t_emb)
        score, keys_norm = self._scores(e)
        idx_flat = torch.argmax(score, dim=1)  # (B·T,)
        with torch.no_grad():  # EMA of the averaged assigned embeddings
            mask = self._sum_mask(idx_flat, B * T).to(dtype=torch.float32)  # (n_e, B·T)
            cnt = 1 + mask.sum(dim=-1, keepdim=True)
            mean = torch.nan_to_num((mask @ e) / cnt)
            new = F.normalize(keys_norm * self.coe_ema + mean * (1.0 - self.coe_ema), p=2.0, dim=-1)
            t_new, k_new = self.t_emb.split_t_f(new)
            self.t_keys.weight.data = t_new.unsqueeze(1)
            self.keys.weight.data = k_new
            idx = idx_flat.view(B, T)
            w = torch.nan_to_num(1.0 / (self._sum_mask(idx_flat, B * T).sum(dim=-1) + 1.0))
            w_cnt = w[idx]  # (B, T)
        score, keys_norm = self._scores(e)
        w_flat = torch.nan_to_num(self.sm(score / self.KT))  # (B·T, n_e)
        w_max = torch.gather(w_flat, -1, idx_flat.unsqueeze(-1)).squeeze(-1).view(B, T)
        v_norm = self.split_vparams_norm(self.vparams.weight)  # (n_e, e_dim)
        v_w = w_flat.view(B * T, 1, self.n_e) @ v_norm.view(1, self.n_e, self.e_dim).detach()
        k_w = w_flat.view(B * T, 1, self.n_e) @ keys_norm.view(1, self.n_e, -1).detach()
        v_w = self.split_vparams_norm(v_w.squeeze(1)).view(B, T, self.e_dim).contiguous()
        k_w = F.normalize(k_w.squeeze(1), p=2.0, dim=-1).view(B, T, -1).contiguous()
        v_hard = self.split_vparams_norm(self.vparams(idx).view(B, T, self.e_dim)).contiguous()
        k_hard = keys_norm[idx.view(-1)].view(B, T, -1).contiguous()
        v_hard = v_w + (v_hard - v_w).detach()
        k_hard = k_w + (k_hard - k_w).detach()
        return idx, k_hard, v_hard, w_max, w_cnt


def get_loss(preds: torch.Tensor, targets: torch.Tensor, lengths: torch.Tensor):  # type: ignore[no-untyped-def]
    """util.get_loss: per-token MSE over the last dim, masked by length, and its mean."""
    B = preds.shape[0]
    max_len = int(torch.max(lengths))
    temp = torch.arange(0, max_len, device=preds.device)[None].expand(B, -1)  # (B, max_len)
    masks = (temp < lengths[:, None].expand(B, max_len)).float()
    losses = torch.mean(
        (preds.reshape(-1, preds.size(-1)) - targets.reshape(-1, targets.size(-1))) ** 2, -1
    )
    losses = losses * masks.reshape(-1)
    return torch.mean(losses), losses.reshape(B, -1)


class PublicInfoCon(nn.Module):
    """AutoCoT in "goal" mode: `step(batch, progress)` is one training_step (without logging)."""

    def __init__(self, state_dim: int, action_dim: int, context: int, max_timestep: int):
        super().__init__()
        n_e, key_dim, e_dim, KT = 10, 128, 128, 0.1
        self.key_net = KeyNet(
            _Cfg(4, context, max_timestep, "wo_key"), state_dim, action_dim, key_dim
        )
        self.rec_net = RecNet(_Cfg(4, context, max_timestep, "-"), state_dim, key_dim + 1)
        self.future_net = FutureNet(
            _Cfg(2, context, max_timestep, "w_key"), state_dim, action_dim, key_dim + 1
        )
        self.sa_net = ExplicitSAHNGPT(
            _Cfg(1, context, max_timestep, "w_key"), state_dim, action_dim, e_dim, KT
        )
        self.key_book = VQClassifierNNTime(key_dim, n_e, e_dim * 2, 2, KT, ema=0.9)
        self.coe_cluster, self.coe_rec, self.vq_turn = 1e-3, 0.1, 0

    def optimizer(self) -> torch.optim.AdamW:
        """configure_optimizers' policy optimizer (decay on Linear weights only)."""
        decay = [
            m.weight for m in self.modules() if isinstance(m, nn.Linear)
        ]  # every Linear here has a weight
        ids = {id(p) for p in decay}
        rest = [p for p in self.parameters() if id(p) not in ids]
        groups = [{"params": decay, "weight_decay": 1e-3}, {"params": rest, "weight_decay": 0.0}]
        return torch.optim.AdamW(groups, lr=1e-4, betas=(0.9, 0.95))

    def get_future_state(self, states: torch.Tensor, indices: torch.Tensor):  # type: ignore[no-untyped-def]
        B, T = indices.shape
        arange_ext = torch.arange(T).view(1, -1).repeat(B, 1)
        mask = indices[:, 1:] != indices[:, :-1]
        last = mask + mask.sum(dim=-1, keepdim=True) - torch.cumsum(mask, dim=-1)
        last = torch.cat([last.to(dtype=torch.bool), torch.zeros(B, 1, dtype=torch.bool)], dim=-1)
        his = torch.full((B, 1), T - 1)
        future = torch.full((B, 1), T - 1)
        for i in range(T - 2, -1, -1):
            his = torch.where(mask[:, i : i + 1], arange_ext[:, i : i + 1], his)
            future = torch.cat([his, future], dim=1)
        idx = future.unsqueeze(-1).repeat(1, 1, states.shape[2])
        return torch.gather(states, 1, idx), last.to(dtype=torch.float32)

    def loss_reward(self, states: torch.Tensor, indices: torch.Tensor) -> torch.Tensor:
        B, T = indices.shape
        for _ in range(self.key_book.n_e):
            self.vq_turn = (self.vq_turn + 1) % self.key_book.n_e
            mask_i = indices == self.vq_turn
            if mask_i.sum() != 0:
                key = self.key_book.vparams(torch.tensor([[self.vq_turn]]))
                key = self.key_book.split_vparams_norm(key).repeat(B, T, 1)  # (B, T, e_dim)
                r_i = self.sa_net.get_reward(states, key)
                return torch.where(mask_i, r_i, 1.0 - r_i)
        raise AssertionError("no concept assigned")

    def losses(self, b: dict[str, torch.Tensor], progress: float) -> torch.Tensor:
        states, timesteps, actions = b["s"], b["t"], b["a"]
        unified_t, lengths = b["unified_t"], b["lengths"]
        half_stop = min(1.0, progress * 2.0)
        self.key_book.reset_oor_r()  # on_train_batch_start
        key_soft, state_trans = self.key_net(states, timesteps, actions)
        idx, key_hard, v_hard, w_max, w_cnt = self.key_book(key_soft, unified_t)
        coe_future = half_stop
        state_future = None
        l_future: torch.Tensor | float = 0.0
        if coe_future > 0.0:
            preds = self.future_net(states, timesteps, actions, key_hard)
            state_future, last_mask = self.get_future_state(states, idx)
            _, ls_future = get_loss(preds, state_future, lengths)
            l_future = torch.mean(ls_future * last_mask)
        recs = self.rec_net(key_hard)
        get_loss(state_trans, states[:, 1:, ...], lengths - 1)  # l_s_trans, logged only
        l_s_recs, _ = get_loss(recs, states, lengths)
        (0.5 + math.cos(progress * math.pi) * 0.5) ** 10  # mask_cluster_rate, logged only
        enough = (w_max < 0.5 + 0.5 * half_stop).to(dtype=torch.float32)
        ls_cluster = torch.neg(torch.log(w_max))
        ls_cluster.mean()  # l_label_cluster, logged only
        action_preds, reward = self.sa_net(states, timesteps, actions, v_hard)
        l_a, _ = get_loss(action_preds, actions, lengths)
        loss = l_a + coe_future * l_future + self.coe_rec * l_s_recs
        reward_i = self.loss_reward(states, idx)  # flag_cluster is True every step
        ls_reward = torch.neg(torch.log(1.0 - reward))
        ls_reward_i = torch.neg(torch.log(1.0 - reward_i))
        n_e = self.key_book.n_e
        return loss + self.coe_cluster * (
            (ls_cluster * enough * w_cnt).sum() / n_e
            + (ls_reward * w_cnt).sum() / n_e
            + ls_reward_i.mean()
        )


def public_batch(b: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Our window batch in the public code's keys: s, a, t (window start, (B, 1)), unified_t, lengths
    (valid steps in the window)."""
    u = b["t"].float() / (b["length"].float()[:, None] - 1.0).clamp(min=1.0)
    return {
        "s": b["states"].clone(),
        "a": b["actions"],
        "t": b["t"][:, :1],  # (B, 1)
        "unified_t": u.clamp(0.0, 1.0),
        "lengths": b["mask"].sum(1),
    }
