"""The population's networks: members of different configurations (widths, depths, input
sizes, LeakyReLU slopes) as one stacked computation, each member computing exactly what it
computes alone.

Two rules make a member's float32 numbers independent of its batchmates, of the population size
and of its slot:

* Every width is zero-padded (padded inputs and units carry zero weights and biases), so padding
  adds only exact zeros. But a matmul's summation order depends on its contraction length (MKL
  picks kernels and blocking by shape), so a contraction padded from 39 to 128 inputs rounds
  differently even though the extra terms are zero. Hence every contraction (a layer's inputs
  in the forward, its outputs in the input gradient, the minibatch rows in the weight gradient)
  is cut at fixed positions (`contraction_edges`: 32, 64, then every 64) and summed block
  after block into the result (baddbmm_ with beta 1). Padding then only appends whole zero
  blocks, each adding exactly 0, and every block is a product of a fixed shape.
* Every other dimension is a multiple of 16 and every member's block of every tensor starts at
  a multiple of 16 floats, so MKL sees the same shapes and alignment for a member at any slot
  and for any population size (sgemm for one member and sgemm_batch for several agree there).

A member shallower than the population skips the layers it lacks (its activation is copied
through unchanged): exact, unlike an identity layer followed by a LeakyReLU, which scales
negative activations by the slope once more.

The per-member LeakyReLU is max(h, slope h) (for 0 < slope < 1 the same numbers as
F.leaky_relu's h > 0 ? h : slope h) and its backward g * max(sign(a), slope) (aten's
leaky_relu_backward, g or g * slope): torch.where with a broadcast mask is ten times slower on
the CPU.

Parameters are member-major: `flat` is (K, P), member k's parameters in row k, layer by layer
(weight (out, in), then bias (out,)), so per-member optimiser scalars broadcast over one axis.
The forward and backward are written out (no autograd), as hpo.agents.batched.networks does.
"""
from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Sequence

import torch

from hpo.agents.batched.networks import WIDTH_QUANTUM

# the first block edges of a contraction, then one every CONTRACTION_STEP: small widths pad to
# 32, large ones by less than 64, and a 300-wide contraction takes 6 blocks
_FIRST_EDGES = (32, 64)
CONTRACTION_STEP = 64


@functools.lru_cache(maxsize=None)
def padded_contraction(length: int) -> int:
    """`length` rounded up to the next edge of the contraction grid (32, 64, 128, 192, ...)."""
    for edge in _FIRST_EDGES:
        if length <= edge:
            return edge
    return -(-length // CONTRACTION_STEP) * CONTRACTION_STEP


@functools.lru_cache(maxsize=None)
def contraction_edges(length: int) -> tuple[int, ...]:
    """The block edges of a contraction of `length` (itself an edge of the grid), from 0."""
    if padded_contraction(length) != length:
        raise ValueError(f"contraction length {length} is not on the grid (next edge {padded_contraction(length)})")
    edges = [0] + [edge for edge in _FIRST_EDGES if edge <= length]
    edges += list(range(edges[-1] + CONTRACTION_STEP, length + 1, CONTRACTION_STEP))
    return tuple(edges)


def blocked_baddbmm_(out: torch.Tensor, a: torch.Tensor, b: torch.Tensor, edges: Sequence[int]) -> torch.Tensor:
    """out += a b, the contraction (a's last axis, b's middle one) block after block at `edges`."""
    for lo, hi in zip(edges, edges[1:]):
        out.baddbmm_(a[:, :, lo:hi], b[:, lo:hi, :])
    return out


def row_sums(x: torch.Tensor, ones: torch.Tensor) -> torch.Tensor:
    """Per member, the sum over the rows of x (K, R, n) -> (K, n), as a blocked product with a
    block of ones (1, 16, R): the order is the grid's, whatever R. (torch.sum's order depends
    on the reduced length and the tensor's strides.) x's columns are padded to a multiple of 16
    for the product, as every other."""
    n = x.shape[2]
    x = torch.nn.functional.pad(x, (0, -n % WIDTH_QUANTUM))
    out = torch.zeros((x.shape[0], WIDTH_QUANTUM, x.shape[2]), dtype=x.dtype, device=x.device)
    return blocked_baddbmm_(out, ones.expand(x.shape[0], -1, -1), x, contraction_edges(x.shape[1]))[:, 0, :n]


@dataclass(frozen=True)
class MemberNet:
    """One member's network: input groups (e.g. a critic's observation then action columns),
    `layers` hidden layers of `hidden` units, `out_features` outputs, the LeakyReLU slope."""

    inputs: tuple[int, ...]
    hidden: int
    layers: int
    out_features: int
    slope: float

    def __post_init__(self):
        if not 0 < self.slope < 1 or self.layers < 1 or self.hidden < 1:
            raise ValueError(f"{self}: needs a slope in (0, 1) and at least one hidden layer of one unit")


@dataclass(frozen=True)
class PopulationShape:
    """The padded shape every member of a population is stored in: each input group's width,
    the hidden width, the number of hidden layers and the outputs, each on the contraction grid."""

    inputs: tuple[int, ...]
    hidden: int
    layers: int
    out_features: int

    @classmethod
    def covering(cls, nets: Sequence[MemberNet]) -> "PopulationShape":
        groups = {len(net.inputs) for net in nets}
        if len(groups) != 1:
            raise ValueError(f"members disagree on their number of input groups: {sorted(groups)}")
        return cls(tuple(padded_contraction(max(widths)) for widths in zip(*(net.inputs for net in nets))),
                   padded_contraction(max(net.hidden for net in nets)), max(net.layers for net in nets),
                   padded_contraction(max(net.out_features for net in nets)))

    def covers(self, net: MemberNet) -> bool:
        return (len(net.inputs) == len(self.inputs) and all(a <= b for a, b in zip(net.inputs, self.inputs))
                and net.hidden <= self.hidden and net.layers <= self.layers and net.out_features <= self.out_features)

    @property
    def in_features(self) -> int:
        return sum(self.inputs)

    def input_edges(self) -> tuple[int, ...]:
        """The first layer's contraction edges: each input group on its own grid, one after another."""
        edges, start = [0], 0
        for width in self.inputs:
            edges += [start + edge for edge in contraction_edges(width)[1:]]
            start += width
        return tuple(edges)

    def layer_shapes(self) -> list[tuple[int, int]]:
        """(out, in) of each layer: the hidden layers, then the output layer."""
        return ([(self.hidden, self.in_features)] + [(self.hidden, self.hidden)] * (self.layers - 1)
                + [(self.out_features, self.hidden)])


class PopulationMLP:
    """K members' MLPs (Linear, LeakyReLU(slope_k), ..., Linear[, Tanh]) in one padded shape.

    Member k occupies row k of `flat` (K, P) and of its gradient `grad`; `weights[j]` (K, out,
    in) and `biases[j]` (K, out) are views of layer j (the hidden layers, then the output layer).
    A member with fewer hidden layers than the shape uses its first ones and skips the rest (its
    output layer is the last). Its real weights sit in the top-left corner of each padded layer,
    its input groups each at the start of theirs. The padding stays exactly zero: padded units
    have zero activations and, with zero weights out of them, zero gradients; skipped layers get
    zero gradients (an optimiser step on a zero gradient from zero moments is zero).
    """

    def __init__(self, shape: PopulationShape, nets: Sequence[MemberNet], squash: bool,
                 device: str | torch.device = "cpu"):
        for k, net in enumerate(nets):
            if not shape.covers(net):
                raise ValueError(f"member {k}: {net} does not fit the population's {shape}")
        self.shape, self.nets, self.squash = shape, list(nets), squash
        self.layer_shapes = shape.layer_shapes()
        sizes = [n for out, inp in self.layer_shapes for n in (out * inp, out)]
        K = len(nets)
        self.flat = torch.zeros((K, sum(sizes)), device=device)
        self.grad = torch.zeros_like(self.flat)
        self.flat.grad = self.grad
        self.weights, self.biases = self.views(self.flat)
        self.weight_grads, self.bias_grads = self.views(self.grad)
        self.slopes = torch.tensor([net.slope for net in nets], dtype=torch.float32, device=device)[:, None, None]
        # skips[j]: the members that lack hidden layer j (every member has layer 0)
        self.skips = [torch.tensor([k for k, net in enumerate(nets) if j >= net.layers], dtype=torch.long,
                                   device=device) for j in range(shape.layers)]
        # the contraction blocks of each layer's weight, as views (the weights change in place):
        # W^T cut along its inputs for the forward, W cut along its outputs for input gradients
        self._edges = [shape.input_edges()] + [contraction_edges(shape.hidden)] * shape.layers
        self._forward_blocks = [[w.transpose(1, 2)[:, lo:hi] for lo, hi in zip(edges, edges[1:])]
                                for w, edges in zip(self.weights, self._edges)]
        self._input_blocks: dict[tuple[int, int, int], list[torch.Tensor]] = {}
        self._ones: dict[int, torch.Tensor] = {}
        self._subsets: dict[tuple[int, ...], PopulationMLP] = {}

    def subset(self, members: Sequence[int]) -> "PopulationMLP":
        """The members `members` (slots, ascending) as a population of their own, holding a copy
        of their current parameters (the whole population itself if all are asked): a member
        computes the same numbers there. Its gradients go back with `take_gradients`."""
        members = tuple(int(k) for k in members)
        if members == tuple(range(len(self.nets))):
            return self
        if members not in self._subsets:
            self._subsets[members] = PopulationMLP(self.shape, [self.nets[k] for k in members], self.squash,
                                                   self.flat.device)
        sub = self._subsets[members]
        sub.flat.copy_(self.flat.index_select(0, torch.as_tensor(members, device=self.flat.device)))
        return sub

    def take_gradients(self, sub: "PopulationMLP", members: Sequence[int]) -> None:
        """The gradients `sub` (from `subset(members)`) computed, into the members' rows of `grad`."""
        if sub is not self:
            self.grad.index_copy_(0, torch.as_tensor(list(members), device=self.grad.device), sub.grad)

    def views(self, flat: torch.Tensor) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
        weights, biases, start = [], [], 0
        for out, inp in self.layer_shapes:
            weights.append(flat[:, start:start + out * inp].view(-1, out, inp))
            start += out * inp
            biases.append(flat[:, start:start + out])
            start += out
        return weights, biases

    def _member_layer(self, k: int, j: int) -> int:
        """The population layer holding member k's layer j (its output layer is the last)."""
        return j if j < self.nets[k].layers else len(self.layer_shapes) - 1

    def _input_columns(self, k: int) -> list[tuple[int, int, int]]:
        """(member column, population column, width) of member k's input groups."""
        columns, member, population = [], 0, 0
        for width, padded in zip(self.nets[k].inputs, self.shape.inputs):
            columns.append((member, population, width))
            member, population = member + width, population + padded
        return columns

    def load_member(self, k: int, weights: Sequence[torch.Tensor], biases: Sequence[torch.Tensor]) -> None:
        """Member k's layers (SB3's (out, in) weights and (out,) biases, hidden layers then output)."""
        net = self.nets[k]
        if len(weights) != net.layers + 1 or len(biases) != net.layers + 1:
            raise ValueError(f"member {k} has {net.layers + 1} layers, got {len(weights)} weights")
        self.flat[k].zero_()
        for j, (weight, bias) in enumerate(zip(weights, biases)):
            layer = self._member_layer(k, j)
            out, inp = weight.shape
            if j == 0:
                for member, population, width in self._input_columns(k):
                    self.weights[0][k, :out, population:population + width] = weight[:, member:member + width]
            else:
                self.weights[layer][k, :out, :inp] = weight
            self.biases[layer][k, :out] = bias

    def member_layers(self, k: int, tensors: tuple[list[torch.Tensor], list[torch.Tensor]] | None = None
                      ) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """Member k's (weight, bias) per layer in SB3's sizes (copies), of the parameters or of
        `tensors` (views laid out like them, e.g. `views(grad)`)."""
        weights, biases = tensors or (self.weights, self.biases)
        net, layers = self.nets[k], []
        for j in range(net.layers + 1):
            layer = self._member_layer(k, j)
            out = net.hidden if j < net.layers else net.out_features
            if j == 0:
                weight = torch.cat([weights[0][k, :out, population:population + width]
                                    for _, population, width in self._input_columns(k)], dim=1)
            else:
                weight = weights[layer][k, :out, :net.hidden]
            layers.append((weight.clone(), biases[layer][k, :out].clone()))
        return layers

    def _linear(self, x: torch.Tensor, j: int) -> torch.Tensor:
        """Layer j: bias, then x W^T added block after block."""
        bias, edges = self.biases[j], self._edges[j]
        out = torch.empty((x.shape[0], x.shape[1], bias.shape[1]), dtype=x.dtype, device=x.device)
        out.copy_(bias[:, None, :])
        for lo, hi, block in zip(edges, edges[1:], self._forward_blocks[j]):
            out.baddbmm_(x[:, :, lo:hi], block)
        return out

    def forward(self, x: torch.Tensor, save: bool = False) -> tuple[torch.Tensor, list[torch.Tensor]]:
        """x (K, R, in) in the population's input layout -> (K, R, out), and (`save`) what
        `backward` needs: each layer's input and each hidden layer's activation."""
        saved = []
        for j in range(self.shape.layers):
            h = self._linear(x, j)
            h = torch.maximum(h, h * self.slopes)      # the per-member LeakyReLU
            if save:
                saved += [x, h]
            if len(self.skips[j]):
                h = h.index_copy(0, self.skips[j], x.index_select(0, self.skips[j]))
            x = h
        out = self._linear(x, self.shape.layers)
        out = torch.tanh(out) if self.squash else out
        return out, saved + [x, out] if save else []

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        return self.forward(x)[0]

    def backward(self, grad: torch.Tensor, saved: list[torch.Tensor], params: bool = True,
                 input_group: int | None = None) -> torch.Tensor | None:
        """From the gradient of the output (K, R, out), rows masked out carrying zeros: the
        parameters' gradients into `grad` (`params`; overwritten), and the gradient of input
        group `input_group` (returned) if asked."""
        *hidden, x_out, out = saved
        g = torch.ops.aten.tanh_backward(grad, out) if self.squash else grad
        last = self.shape.layers
        if params:
            self._layer_gradients(last, g, x_out)
        g = self._input_gradient(g, last)
        for j in range(last - 1, -1, -1):
            x, h = hidden[2 * j], hidden[2 * j + 1]
            skips = self.skips[j]
            g_layer = g.index_fill(0, skips, 0.0) if len(skips) else g
            g_layer = g_layer * torch.maximum(torch.sign(h), self.slopes)   # aten's leaky_relu_backward
            if params:
                self._layer_gradients(j, g_layer, x)
            if j == 0:
                break
            g_x = self._input_gradient(g_layer, j)
            g = g_x.index_copy_(0, skips, g.index_select(0, skips)) if len(skips) else g_x
        if input_group is None:
            return None
        start = sum(self.shape.inputs[:input_group])
        return self._input_gradient(g_layer, 0, slice(start, start + self.shape.inputs[input_group]))

    def _input_gradient(self, g: torch.Tensor, j: int, columns: slice = slice(None)) -> torch.Tensor:
        """g W_j[:, columns], block after block along layer j's outputs."""
        start, stop, _ = columns.indices(self.weights[j].shape[2])
        edges = contraction_edges(self.weights[j].shape[1])
        if (j, start, stop) not in self._input_blocks:
            self._input_blocks[j, start, stop] = [self.weights[j][:, lo:hi, start:stop] for lo, hi in zip(edges,
                                                                                                          edges[1:])]
        out = torch.zeros((g.shape[0], g.shape[1], stop - start), dtype=g.dtype, device=g.device)
        for lo, hi, block in zip(edges, edges[1:], self._input_blocks[j, start, stop]):
            out.baddbmm_(g[:, :, lo:hi], block)
        return out

    def _layer_gradients(self, j: int, g: torch.Tensor, x: torch.Tensor) -> None:
        """Layer j's weight gradient g^T x and bias gradient (row sums of g), both blocked over
        the rows."""
        rows = g.shape[1]
        weight_grad = torch.zeros_like(self.weights[j])
        blocked_baddbmm_(weight_grad, g.transpose(1, 2), x, contraction_edges(rows))
        self.weight_grads[j].copy_(weight_grad)
        if rows not in self._ones:
            self._ones[rows] = torch.ones((1, WIDTH_QUANTUM, rows), dtype=g.dtype, device=g.device)
        self.bias_grads[j].copy_(row_sums(g, self._ones[rows]))
