"""Stacked MLPs: the G = R * N actors (or critics) of R runs x N agents in one flat tensor.

A network family lives in one float32 tensor `flat [G, P']` (P parameters, zero-padded to P'):
row g = r * N + n is stacked network g, and layer i is the pair of views w_i [G, in_i, out_i] (x @ w, the transpose of
nn.Linear.weight) and b_i [G, 1, out_i] into each row. Forward passes are `torch.bmm` over
the G axis with the bias added by `affine` (strided batches are free for bmm), so there is no
Python loop over agents or runs;
Adam, per-agent clipping, aggregation, mixing and soft updates are single row-wise ops on `flat`.
`forward_keep` / `backward_keep` are the training pass: the forward keeps each layer's input and
the backward, written by hand with autograd's ops (same bits on the CPU), puts dL/dw and dL/db
into the rows of the flat gradient (no autograd graph, no `.grad` tensors per layer).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Literal, overload

import torch

Layers = list[tuple[torch.Tensor, torch.Tensor]]
Bias = Literal["into", "after"]


@dataclass(frozen=True)
class Layout:
    """Offsets of the layers of an MLP with sizes (in, hidden..., out) in a parameter row."""

    sizes: tuple[int, ...]
    count: int  # G, the number of stacked networks

    @property
    def layers(self) -> list[tuple[int, int, int]]:
        """(fan_in, fan_out, offset of w_i; b_i follows it) per layer."""
        out, off = [], 0
        for fan_in, fan_out in zip(self.sizes[:-1], self.sizes[1:], strict=True):
            out.append((fan_in, fan_out, off))
            off += fan_in * fan_out + fan_out
        return out

    @property
    def per_net(self) -> int:
        """Parameters of one network (P)."""
        return sum(i * o + o for i, o in zip(self.sizes[:-1], self.sizes[1:], strict=True))

    @property
    def row(self) -> int:
        """Row length of `flat`: P padded with zeros to a multiple of 16 floats (64 bytes).

        Vectorised element-wise kernels (fused Adam) treat a tensor's tail and cache-line task
        boundaries with other instructions; aligned rows put every run's parameters in the
        same positions relative to them, so R stacked runs stay bit-identical to each alone.
        """
        return -(-self.per_net // 16) * 16

    def matmul_macs(self) -> int:
        """Multiply-accumulates of one forward pass, per sample and network."""
        return sum(i * o for i, o in zip(self.sizes[:-1], self.sizes[1:], strict=True))


def views(flat: torch.Tensor, layout: Layout) -> Layers:
    """[(w [G, in, out], b [G, 1, out])] views into the rows of `flat [G, P]`."""
    G = flat.shape[0]
    return [(flat[:, off : off + i * o].view(G, i, o), flat[:, off + i * o : off + i * o + o].view(G, 1, o))
            for i, o, off in layout.layers]


class Stack:
    """One family (all actors or all critics): parameters `flat [G, P]`, `grad [G, P]`, and
    leaf per-layer `layers` that alias `flat` (Adam's in-place steps on `flat` move them too)."""

    def __init__(self, layout: Layout, flat: torch.Tensor, split_first: int | None = None,
                 grad: torch.Tensor | None = None) -> None:
        self.layout, self.flat, self._split_first = layout, flat, split_first
        if grad is None:  # a family of its own: the optimiser reads flat.grad
            grad = torch.zeros_like(flat)
            flat.grad = grad
        self.grad = grad
        self.layers: Layers = [(w.requires_grad_(True), b.requires_grad_(True))
                               for w, b in views(flat.detach(), layout)]
        # [w_0, b_0, w_1, b_1, ...] views into `grad` (the critic's w_0 as its state and action rows)
        self.grad_views = [t for wb in views(self.grad, layout) for t in wb]
        # w_0[:k] and w_0[k:] (the critic's state and action rows) as leaves of their own, so
        # autograd never slices w_0 (they are contiguous pieces of the same row).
        self.split: tuple[torch.Tensor, torch.Tensor] | None = None
        if split_first is not None:
            k, w0 = split_first, self.layers[0][0]
            self.split = (w0.detach()[:, :k].requires_grad_(True), w0.detach()[:, k:].requires_grad_(True))
            gw0 = self.grad_views[0]
            self.grad_views[0:1] = [gw0[:, :k], gw0[:, k:]]

    def rows(self, start: int, stop: int) -> Stack:
        """Networks start:stop as a Stack of their own whose leaves and `grad` alias this one's
        rows (a backward pass through it fills those rows of `grad`)."""
        return Stack(replace(self.layout, count=stop - start), self.flat[start:stop], self._split_first,
                     self.grad[start:stop])

    def leaves(self) -> list[torch.Tensor]:
        first = list(self.split) if self.split is not None else [self.layers[0][0]]
        return first + [t for wb in self.layers for t in wb][1:]


def init_flat(layout: Layout, runs: int, generators: Sequence[torch.Generator], shared: bool = False) -> torch.Tensor:
    """Parameters [G, P] of R runs x N = G / R nets, initialised like nn.Linear's default.

    Kaiming-uniform with a = sqrt(5): weights and biases of a layer with fan_in k are
    U(-1/sqrt(k), 1/sqrt(k)). Run r draws, per layer, weights [N, out, in] then biases [N, out]
    from `generators[r]` only, so its init does not depend on the other runs. `shared` draws one
    net per run ([1, out, in], [1, out]) and gives it to all N agents: FedAvg's common initial
    model (McMahan et al. 2017), without which a parameter average mixes unrelated networks.
    """
    N = layout.count // runs
    k = 1 if shared else N
    flat = torch.zeros(layout.count, layout.row)
    for r, g in enumerate(generators):
        for (w, b), fan_in, fan_out in zip(views(flat, layout), layout.sizes[:-1], layout.sizes[1:], strict=True):
            bound = 1.0 / math.sqrt(fan_in)
            w[r * N : (r + 1) * N] = (torch.rand(k, fan_out, fan_in, generator=g) * (2 * bound) - bound).transpose(1, 2)
            b[r * N : (r + 1) * N, 0] = torch.rand(k, fan_out, generator=g) * (2 * bound) - bound
    return flat


def affine(x: torch.Tensor, w: torch.Tensor, b: torch.Tensor, bias: Bias = "into") -> torch.Tensor:
    """x @ w + b for x [G, B, in], w [G, in, out], b [G, 1, out] (or any addend of x @ w's shape).

    bias "into": torch.baddbmm(b, x, w), the product accumulated onto the broadcast bias.
    bias "after": torch.bmm(x, w).add_(b), in place on bmm's output (bmm's backward needs its
    inputs, not its result). "after" is 4% faster per gradient step at paper-45 (baddbmm first
    copies the broadcast bias into its output, one more pass over [G, B, out]; docs/performance.md).
    On this CPU build (MKL) the two give the same float32 sums for minibatch rows (B > 1),
    checked at the layer shapes of paper-30/45 (B = 32, 256) and by whole trainings that match
    tensor for tensor; for a single row (B = 1, acting in one env) they differ in the last bit,
    so acting and evaluation keep "into". Elsewhere (other BLAS, a GPU, far larger layers whose
    GEMM splits the inner sum) only the value, not the bits, is the same: that affects sameness
    with earlier versions, not correctness.
    """
    return torch.baddbmm(b, x, w) if bias == "into" else torch.bmm(x, w).add_(b)


def forward(layers: Sequence[tuple[torch.Tensor, torch.Tensor]], x: torch.Tensor,
            bias: Bias = "into") -> torch.Tensor:
    """ReLU MLP on x [G, B, in] -> [G, B, out] (no output activation); `bias` as in `affine`."""
    return forward_keep(layers, x, bias)[0]


def forward_keep(layers: Sequence[tuple[torch.Tensor, torch.Tensor]], x: torch.Tensor,
                 bias: Bias = "after") -> tuple[torch.Tensor, list[torch.Tensor]]:
    """`forward` that also returns each layer's input [x, h_1, ...] (h_i = the ReLU output of
    layer i - 1), what `backward_keep` needs."""
    inputs = [x]
    for w, b in layers[:-1]:  # ReLU in place: the product's backward needs its inputs only
        inputs.append(torch.relu_(affine(inputs[-1], w, b, bias)))
    w, b = layers[-1]
    return affine(inputs[-1], w, b, bias), inputs


@overload
def backward_keep(layers: Sequence[tuple[torch.Tensor, torch.Tensor]], inputs: Sequence[torch.Tensor],
                  grad_out: torch.Tensor, grad_views: Sequence[torch.Tensor] | None = None,
                  input_grad: Literal[True] = True) -> torch.Tensor: ...
@overload
def backward_keep(layers: Sequence[tuple[torch.Tensor, torch.Tensor]], inputs: Sequence[torch.Tensor],
                  grad_out: torch.Tensor, grad_views: Sequence[torch.Tensor] | None = None, *,
                  input_grad: Literal[False]) -> None: ...
def backward_keep(layers: Sequence[tuple[torch.Tensor, torch.Tensor]], inputs: Sequence[torch.Tensor],
                  grad_out: torch.Tensor, grad_views: Sequence[torch.Tensor] | None = None,
                  input_grad: bool = True) -> torch.Tensor | None:
    """By hand, the backward pass of `forward_keep` for dL/d(output) `grad_out`: dL/dw_i and
    dL/db_i into `grad_views` ([w_0, b_0, w_1, ...] of `layers`, overwritten; None for frozen
    layers), and dL/dx returned (None without `input_grad`). It consumes `inputs[1:]`: once a
    layer's input has served its last read, its memory takes the next gradient (0.6 ms less per
    R = 10 gradient step at paper-45, two A/B runs of 12 blocks).

    The ops are those autograd runs for bmm(h, w).add_(b) and relu_ (derivatives.yaml):
    dL/dw = h^T @ g, dL/db = g summed over the batch rows (sum_to), dL/dh = g @ w^T, then
    threshold_backward(g, relu's output, 0), so on this CPU build the results are autograd's
    bit for bit (tests/test_learn_math.py::test_manual_gradients_equal_autograd).
    """
    g = grad_out
    for i in reversed(range(len(layers))):
        w, _ = layers[i]
        if grad_views is not None:
            weight_grad(inputs[i], g, grad_views[2 * i])
            torch.sum(g, 1, keepdim=True, out=grad_views[2 * i + 1])
        if i == 0 and not input_grad:
            return None
        # dL/dh_i into the memory of h_(i+1), read for the last time in the previous iteration (the
        # same bits: a contiguous output of the same shape), when the sizes agree: warm memory, not new
        dead = inputs[i + 1] if i + 1 < len(inputs) else None
        if w.shape[2] == 1:
            # a one-wide layer (the critic's Q): g [G, B, 1] @ w^T [G, 1, in] has one product per
            # element and nothing to sum, so the broadcast product gives bmm's values and bits (up
            # to the sign of a zero: a GEMM adds the product to +0); MKL's K = 1 batched GEMM is
            # far slower on some CPUs (docs/performance.md, session 10)
            g = torch.mul(g, w.transpose(1, 2))
        elif dead is not None and dead.shape == (*g.shape[:2], w.shape[1]):
            g = torch.bmm(g, w.transpose(1, 2), out=dead)
        else:
            g = g.bmm(w.transpose(1, 2))
        if i > 0:
            relu_backward_(g, inputs[i])
    return g


def relu_backward_(g: torch.Tensor, h: torch.Tensor) -> torch.Tensor:
    """g <- threshold_backward(g, h, 0) in place (dL/dz of h = relu(z) from dL/dh; autograd's op
    and bits). In place, the result goes to the cache lines bmm has just written g to, not to
    new, cold memory: 0.45 ms less per R = 10 gradient step at paper-45 (median of 12 A/B blocks)."""
    return torch.ops.aten.threshold_backward.grad_input(g, h, 0, grad_input=g)


def weight_grad(x: torch.Tensor, g: torch.Tensor, out: torch.Tensor) -> None:
    """out [G, in, out] (a strided view into a flat gradient) = x^T @ g, for x [G, B, in], g [G, B, out].

    Computed contiguous, as autograd does, then copied: bmm's bits can depend on its output's
    strides, in ways that differ between CPUs and thread counts (docs/performance.md, session 10)."""
    out.copy_(torch.bmm(x.transpose(1, 2), g))
