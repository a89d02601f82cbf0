"""Transformer building blocks shared by every DECAMP module: pure PyTorch, fused SDPA.

Every attention takes an additive key bias built once per sequence by
:func:`key_padding_bias` (0 for a real key, −inf for padding or an empty view), so no
block ever sees a data-dependent shape. A sequence whose keys are all excluded attends to
all of them instead (its outputs are garbage but finite, and the callers never read them).

Few operator calls per block (each is host time on a GPU, where a step at this size is
bound by them): the blocks run on the flattened (B·S, D) token matrix, so every Linear is
one ``addmm`` (a 3-D input adds a ``view`` before and after it, forward and backward), and
dropout is one fused ``native_dropout`` (``F.dropout`` on a CPU tensor is four calls).
"""

from __future__ import annotations

from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

#: Standard deviation of the truncated-normal init of Linear / Embedding weights (ViT/MAE).
INIT_STD = 0.02
#: Truncation of that normal, in standard deviations.
INIT_TRUNCATION = 2.0


def init_weights(module: nn.Module) -> None:
    """The one weight-init rule, for ``model.apply(init_weights)``.

    Linear weights Xavier uniform (the rule of MAE and Forecast-MAE: it keeps the signal's
    scale through the embedders' stacks of plain Linear layers), Embedding weights ~
    trunc-normal(0, INIT_STD) cut at ±INIT_TRUNCATION·std, Linear biases zero, LayerNorm
    weight one and bias zero. A Conv1d (the embedders' step layers) is initialised as the
    Linear over its kernel's concatenated steps it computes: the same values, drawn in the
    same order, as the embedders wrote when they were such Linears. Other modules are left
    alone (free ``nn.Parameter`` tensors are initialised by their owner with
    :func:`init_tensor`).
    """
    if isinstance(module, nn.Linear):
        nn.init.xavier_uniform_(module.weight)
        if module.bias is not None:
            nn.init.zeros_(module.bias)
    elif isinstance(module, nn.Conv1d):
        out, width, kernel = module.weight.shape
        linear = torch.empty(out, kernel * width)  # step-major: [x_t, x_{t+1}, ...]
        nn.init.xavier_uniform_(linear)
        with torch.no_grad():
            module.weight.copy_(linear.view(out, kernel, width).permute(0, 2, 1))
        if module.bias is not None:
            nn.init.zeros_(module.bias)
    elif isinstance(module, nn.Embedding):
        init_tensor(module.weight)
    elif isinstance(module, nn.LayerNorm):
        if module.weight is not None:
            nn.init.ones_(module.weight)
        if module.bias is not None:
            nn.init.zeros_(module.bias)


def init_tensor(tensor: Tensor, std: float = INIT_STD) -> None:
    """Trunc-normal(0, std) cut at ±INIT_TRUNCATION·std, in place: the rule of
    :func:`init_weights` for a free tensor (``std`` = INIT_STD unless told)."""
    bound = INIT_TRUNCATION * std
    nn.init.trunc_normal_(tensor, mean=0.0, std=std, a=-bound, b=bound)


def key_padding_bias(key_valid: Tensor) -> Tensor:
    """Additive attention bias from a key-validity mask.

    Args:
        key_valid: (B, S) bool, True = the token may be attended to.

    Returns:
        (B, 1, 1, S) float32: 0 where valid, −inf elsewhere. A row with no valid key gets
        all zeros (attend to everything) so softmax never divides by zero.
    """
    B, S = key_valid.shape
    usable = key_valid | ~key_valid.any(dim=-1, keepdim=True)
    bias = torch.zeros(B, 1, 1, S, dtype=torch.float32, device=key_valid.device)
    return bias.masked_fill(~usable.view(B, 1, 1, S), float("-inf"))


def masked_mean(x: Tensor, valid: Tensor) -> Tensor:
    """Mean over the token axis of the valid tokens.

    Args:
        x: (B, S, D).
        valid: (B, S) bool.

    Returns:
        (B, D); zeros for a row without valid tokens.
    """
    weight = valid.to(x.dtype).unsqueeze(-1)
    return (x * weight).sum(dim=1) / weight.sum(dim=1).clamp(min=1.0)


def relu(x: Tensor) -> Tensor:
    """ReLU, as ``threshold(x, 0, 0)``: the same values (except +0 where ``relu`` keeps a
    −0) and the same gradient, two calls fewer. ``relu``'s backward reads its saved output,
    which costs a ``detach`` forward and another backward; ``threshold``'s reads its input."""
    return F.threshold(x, 0.0, 0.0)


class ReLU(nn.Module):
    """``nn.ReLU`` computed by :func:`relu` (no parameters: the same state dict)."""

    def forward(self, x: Tensor) -> Tensor:
        """(...) → (...)."""
        return relu(x)


class _LinearFunction(torch.autograd.Function):
    """``F.linear`` with a backward of four calls fewer (tests/test_model.py counts them).

    Autograd's backward of ``addmm(b, x, W.t())`` transposes four times (``W.t()`` back for
    the input's gradient, ``x.t()`` for ``x.t() @ g``, that product back for the weight's
    gradient, which then is not in the weight's layout), and a 3-D input adds a ``view``.
    This one computes ``g @ W``, ``g.t() @ x`` (in W's layout) and ``g.sum(0)``: the same
    products, equal bit for bit to ``nn.Linear``'s on the AVX-512 EPYC at the default's and
    the paper's sizes (losses and every gradient of a training step). Under autocast it casts
    its inputs as autocast would and computes in that dtype; the engine casts the gradients
    back to the inputs' dtypes.
    """

    @staticmethod
    def forward(
        ctx: Any, x: Tensor, weight: Tensor, bias: Tensor | None, weight_t: Tensor | None
    ) -> Tensor:
        *lead, _ = x.shape
        out_features, in_features = weight.shape
        device = x.device.type
        if torch.is_autocast_enabled(device):
            dtype = torch.get_autocast_dtype(device)
            if weight.dtype != dtype:
                weight_t = None  # the cast makes a new weight: its own transpose
            x, weight = x.to(dtype), weight.to(dtype)
            bias = None if bias is None else bias.to(dtype)
        if weight_t is None:
            weight_t = weight.t()
        flat = x.dim() == 2  # the blocks' (B·S, D) matrices: no reshape either way
        x2 = x if flat else x.reshape(-1, in_features)  # (M, in)
        with torch.autocast(device_type=device, enabled=False):
            out = x2.mm(weight_t) if bias is None else torch.addmm(bias, x2, weight_t)
        ctx.save_for_backward(x2, weight)
        ctx.lead = None if flat else lead
        ctx.has_bias = bias is not None
        return out if flat else out.view(*lead, out_features)

    @staticmethod
    def backward(
        ctx: Any, grad: Tensor
    ) -> tuple[Tensor | None, Tensor | None, Tensor | None, None]:
        x2, weight = ctx.saved_tensors
        out_features, in_features = weight.shape
        g = grad if ctx.lead is None else grad.reshape(-1, out_features)  # (M, out)
        grad_x = grad_w = grad_b = None
        if ctx.needs_input_grad[0]:
            grad_x = g.mm(weight)
            grad_x = grad_x if ctx.lead is None else grad_x.view(*ctx.lead, in_features)
        if ctx.needs_input_grad[1]:
            grad_w = g.t().mm(x2)  # (out, in), the weight's layout
        if ctx.has_bias and ctx.needs_input_grad[2]:
            grad_b = g.sum(0)
        return grad_x, grad_w, grad_b, None


def linear(
    x: Tensor, weight: Tensor, bias: Tensor | None = None, weight_t: Tensor | None = None
) -> Tensor:
    """``F.linear`` (``(..., in)`` → ``(..., out)``), through :class:`_LinearFunction` when a
    gradient will flow (its backward has fewer calls); ``F.linear`` itself otherwise.

    ``weight_t``: ``weight.t()`` made earlier (:meth:`Linear.weight_t`), which saves the
    forward's ``t`` call; no gradient flows through it (the weight's comes from ``weight``).
    """
    needs_grad = x.requires_grad or weight.requires_grad
    if bias is not None:
        needs_grad = needs_grad or bias.requires_grad
    if not (needs_grad and torch.is_grad_enabled()):
        return F.linear(x, weight, bias)
    out: Tensor = _LinearFunction.apply(x, weight, bias, weight_t)
    return out


class Linear(nn.Linear):
    """``nn.Linear`` computed by :func:`linear`: the same parameters, values and state-dict
    keys, five calls fewer per training step (four backward, one forward). Every Linear of
    the model is one."""

    _weight_t: Tensor | None = None

    def weight_t(self) -> Tensor | None:
        """``weight.t()`` as a view kept between steps, or None where it cannot be kept.

        A transposed view of the parameter's storage sees every in-place update of it (the
        optimizer's, ``load_state_dict``'s), so it is made once, not once per step. It is
        made again when the weight's storage, layout, dtype or device changed (``.to``,
        ``.data =``), and not kept inside ``torch.compile`` (a compiled graph transposes for
        free). It carries no gradient: :func:`linear` takes the weight's from ``weight``.
        """
        if torch.compiler.is_compiling():
            return None
        w = self.weight
        wt = self._weight_t
        if (
            wt is None
            or wt.data_ptr() != w.data_ptr()
            or wt.device != w.device
            or wt.dtype != w.dtype
            or wt.shape != (w.shape[1], w.shape[0])
            or wt.stride() != (w.stride(1), w.stride(0))
        ):
            wt = w.detach().t()
            self._weight_t = wt
        return wt

    def forward(self, x: Tensor) -> Tensor:
        """(..., in) → (..., out)."""
        return linear(x, self.weight, self.bias, self.weight_t())


class Float32Linear(Linear):
    """A Linear that always runs in float32, autocast or not: the regression heads, whose
    outputs are metres (bf16 would round a 50 m offset to 0.25 m)."""

    def forward(self, x: Tensor) -> Tensor:
        """(..., in) any float dtype → (..., out) float32."""
        with torch.autocast(device_type=x.device.type, enabled=False):
            weight_t = self.weight_t() if self.weight.dtype == torch.float32 else None
            return linear(x.float(), self.weight.float(), self.bias.float(), weight_t)


class Dropout(nn.Dropout):
    """``nn.Dropout`` as one fused ``native_dropout`` call (forward and backward).

    The same distribution as ``F.dropout`` (keep with probability 1 − p, scale by
    1 / (1 − p)); on a GPU ``F.dropout`` takes this kernel itself, on a CPU it is four
    calls. The identity (no call) in eval mode or at p = 0.
    """

    def forward(self, x: Tensor) -> Tensor:
        """(...) → (...)."""
        if not self.training or self.p == 0.0:
            return x
        return torch.native_dropout(x, self.p, True)[0]


class MLP(nn.Module):
    """Linear → GELU → Linear → Dropout (dropout on the output, i.e. the residual branch)."""

    def __init__(self, dim: int, hidden: int, out_dim: int | None = None, dropout: float = 0.0):
        super().__init__()
        self.fc1 = Linear(dim, hidden)
        self.fc2 = Linear(hidden, dim if out_dim is None else out_dim)
        self.dropout = Dropout(dropout)

    def forward(self, x: Tensor) -> Tensor:
        """(..., dim) → (..., out_dim)."""
        return self.dropout(self.fc2(F.gelu(self.fc1(x))))


def _heads(x: Tensor, B: int, H: int, parts: int) -> tuple[Tensor, ...]:
    """Split a (B·S, parts·D) projection into ``parts`` (B, H, S, D / H) head tensors."""
    S = x.shape[0] // B
    dh = x.shape[1] // (parts * H)
    return x.view(B, S, parts, H, dh).permute(2, 0, 3, 1, 4).unbind(0)


class MultiHeadAttention(nn.Module):
    """Multi-head attention on ``F.scaled_dot_product_attention`` (self or cross).

    Self-attention (``kv is None``) uses one fused QKV projection; cross-attention projects
    the query and the key/value sequences separately. No dropout on the attention weights:
    it would force SDPA off its fused CPU kernel (about 2× the attention cost); the blocks
    apply dropout to the residual branches instead.
    """

    def __init__(self, dim: int, heads: int):
        super().__init__()
        if dim % heads != 0:
            raise ValueError(f"model.dim={dim} must be divisible by model.heads={heads}")
        self.heads = heads
        self.qkv = Linear(dim, 3 * dim)
        self.out = Linear(dim, dim)

    def forward(self, x: Tensor, bias: Tensor, kv: Tensor | None = None) -> Tensor:
        """Attend from ``x`` to ``kv`` (or to ``x`` itself), on flattened token matrices.

        Args:
            x: (B·Q, D) queries.
            bias: (B, 1, 1, S) additive key bias from :func:`key_padding_bias`, in the
                queries' dtype (:func:`attention_bias`).
            kv: (B·S, D) keys/values, or None for self-attention (S = Q).

        Returns:
            (B·Q, D).
        """
        B = bias.shape[0]
        H = self.heads
        if kv is None:
            q, k, v = _heads(self.qkv(x), B, H, 3)
        else:
            D = x.shape[1]
            w_q, w_kv = self.qkv.weight.split([D, 2 * D])
            b_q, b_kv = self.qkv.bias.split([D, 2 * D])
            (q,) = _heads(linear(x, w_q, b_q), B, H, 1)
            k, v = _heads(linear(kv, w_kv, b_kv), B, H, 2)
        y = F.scaled_dot_product_attention(q, k, v, attn_mask=bias.to(q.dtype))
        # SDPA's output is laid out (B, Q, H, D / H) in memory, so this is a view
        return self.out(y.transpose(1, 2).reshape(x.shape))


class TransformerBlock(nn.Module):
    """Pre-norm self-attention block: x += Drop(Attn(LN(x))); x += Drop(MLP(LN(x)))."""

    def __init__(self, dim: int, heads: int, mlp_ratio: float, dropout: float):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim)
        self.attn = MultiHeadAttention(dim, heads)
        self.norm2 = nn.LayerNorm(dim)
        self.mlp = MLP(dim, int(dim * mlp_ratio), dropout=dropout)
        self.dropout = Dropout(dropout)

    def forward(self, x: Tensor, bias: Tensor) -> Tensor:
        """(B·S, D) with (B, 1, 1, S) key bias → (B·S, D)."""
        x = x + self.dropout(self.attn(self.norm1(x), bias))
        return x + self.mlp(self.norm2(x))


class CrossAttentionBlock(nn.Module):
    """Pre-norm cross-attention block: q += Drop(Attn(LN(q), LN(kv))); q += Drop(MLP(LN(q)))."""

    def __init__(self, dim: int, heads: int, mlp_ratio: float, dropout: float):
        super().__init__()
        self.norm_q = nn.LayerNorm(dim)
        self.norm_kv = nn.LayerNorm(dim)
        self.attn = MultiHeadAttention(dim, heads)
        self.norm2 = nn.LayerNorm(dim)
        self.mlp = MLP(dim, int(dim * mlp_ratio), dropout=dropout)
        self.dropout = Dropout(dropout)

    def forward(self, q: Tensor, kv: Tensor, bias: Tensor) -> Tensor:
        """(B·Q, D) queries, (B·S, D) memory with (B, 1, 1, S) key bias → (B·Q, D)."""
        q = q + self.dropout(self.attn(self.norm_q(q), bias, kv=self.norm_kv(kv)))
        return q + self.mlp(self.norm2(q))


def attention_bias(key_valid: Tensor, like: Tensor) -> Tensor:
    """:func:`key_padding_bias` of ``key_valid`` in the dtype attention will run in on
    ``like``'s device: autocast's when it is on (one cast per stack, not one per block).

    Args:
        key_valid: (B, S) bool.
        like: a tensor on the device the attention runs on.

    Returns:
        (B, 1, 1, S).
    """
    return cast_bias(key_padding_bias(key_valid), like)


def cast_bias(bias: Tensor, like: Tensor) -> Tensor:
    """A float32 :func:`key_padding_bias` in the dtype attention will run in on ``like``'s
    device (autocast's when it is on; ``bias`` itself otherwise)."""
    device = like.device.type
    if torch.is_autocast_enabled(device):
        return bias.to(torch.get_autocast_dtype(device))
    return bias


class TransformerStack(nn.Module):
    """``depth`` pre-norm self-attention blocks and a final LayerNorm."""

    def __init__(self, dim: int, heads: int, depth: int, mlp_ratio: float, dropout: float):
        super().__init__()
        self.blocks = nn.ModuleList(
            TransformerBlock(dim, heads, mlp_ratio, dropout) for _ in range(depth)
        )
        self.norm = nn.LayerNorm(dim)

    def forward(self, x: Tensor, key_valid: Tensor, bias: Tensor | None = None) -> Tensor:
        """(B, S, D) tokens and (B, S) bool key validity → (B, S, D).

        ``bias`` (B, 1, 1, S), :func:`attention_bias` of ``key_valid``, when the caller
        has it already (one sequence read by several stacks).
        """
        B, S, D = x.shape
        if bias is None:
            bias = attention_bias(key_valid, x)
        h = x.reshape(B * S, D)
        for block in self.blocks:
            h = block(h, bias)
        return self.norm(h).view(B, S, D)


class CrossAttentionStack(nn.Module):
    """``depth`` cross-attention blocks (queries attend to a fixed memory), final LayerNorm."""

    def __init__(self, dim: int, heads: int, depth: int, mlp_ratio: float, dropout: float):
        super().__init__()
        self.blocks = nn.ModuleList(
            CrossAttentionBlock(dim, heads, mlp_ratio, dropout) for _ in range(depth)
        )
        self.norm = nn.LayerNorm(dim)

    def forward(
        self, q: Tensor, memory: Tensor, key_valid: Tensor, bias: Tensor | None = None
    ) -> Tensor:
        """(B, Q, D) queries, (B, S, D) memory, (B, S) bool memory validity → (B, Q, D);
        ``bias`` as in :meth:`TransformerStack.forward`."""
        B, Q, D = q.shape
        if bias is None:
            bias = attention_bias(key_valid, q)
        h = q.reshape(B * Q, D)
        kv = memory.reshape(-1, D)
        for block in self.blocks:
            h = block(h, kv, bias)
        return self.norm(h).view(B, Q, D)
