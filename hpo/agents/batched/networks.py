"""The engine's networks: K copies of one SB3 MLP as stacked tensors, with the forward and the
backward written out, and each seed's slice of an optimiser over them."""
from __future__ import annotations

from typing import Any, Sequence

import torch
from torch import nn

# Every feature width of a stacked layer (inputs, hidden units, outputs) is stored zero-padded
# to a multiple of this. MKL picks its matmul kernel by shape, by batch count (torch calls
# sgemm for a batch of one and sgemm_batch otherwise) and by data alignment: with odd widths
# (an actor's 6 outputs, the critic's one, a 33-wide observation) a seed's product rounds
# differently alone, in a batch, or in another slot (up to ~1e-5), and training amplifies that
# into another agent. With every width a multiple of 16 floats (64 bytes) the products measured
# bit-identical across K = 1..33, slots and row counts on AVX2 MKL (tests/test_batched.py).
WIDTH_QUANTUM = 16


def padded_width(width: int) -> int:
    """`width` rounded up to a multiple of WIDTH_QUANTUM."""
    return -(-width // WIDTH_QUANTUM) * WIDTH_QUANTUM


def stacked_linear(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
    """nn.Linear for each seed: x (K, B, in), weight (K, out, in), bias (K, out) -> (K, B, out)."""
    return torch.baddbmm(bias[:, None, :], x, weight.transpose(1, 2))


class StackedMLP:
    """K copies of one SB3 MLP (Linear, LeakyReLU(slope), ..., Linear[, Tanh]) as stacked tensors,
    with its forward and backward written out (no autograd graph).

    Each layer is stored zero-padded to widths of multiples of WIDTH_QUANTUM (`shapes`; the SB3
    sizes are `sizes`): the padded inputs and units carry zero weights and biases, so they are
    zero in every activation and their gradients are exactly zero, and so are Adam's, RMSprop's
    and SGD's steps on them: they stay zero. Callers see the SB3 widths: `forward` pads its
    input and returns the real outputs, `backward` takes and returns real widths.

    All parameters live in one flat tensor, `flat`: layer by layer, weight (K, out, in) then bias
    (K, out), each block contiguous; the layers are views of it (`params`), and its gradient
    `grad` (also `flat.grad`, for the optimiser) is laid out alike (`grads`). Its optimiser and
    its Polyak update are then a few elementwise ops on one tensor rather than a few per layer:
    the same numbers (every op is elementwise).

    `backward` is what autograd runs through the padded stacked_linear, leaky_relu_ and tanh,
    op for op: the same kernels on the same operands in the same order (baddbmm's input and
    weight gradients as bmm products, the bias gradient as the sum over the batch, aten's
    leaky_relu_backward of the in-place op and tanh_backward), so the same float32 numbers
    (test_batched checks them bit for bit), without building and walking a graph. The hidden
    layers' activations are computed in place, which also saves time. `names` are the SB3
    state-dict keys of the layers (e.g. "actor.mu.0"), so a seed's weights go back into its SB3
    policy unchanged.
    """

    def __init__(self, names: list[str], weights: list[torch.Tensor], biases: list[torch.Tensor],
                 slope: float, squash: bool):
        if slope <= 0:
            raise ValueError(f"slope = {slope}: the in-place LeakyReLU needs a positive slope")
        self.names, self.slope, self.squash = names, slope, squash
        parts = [p.detach() for pair in zip(weights, biases) for p in pair]   # SB3's order: weight, bias per layer
        self.sizes = [p.shape for p in parts]
        self.shapes = [torch.Size([p.shape[0], *map(padded_width, p.shape[1:])]) for p in parts]
        self.flat = torch.zeros(sum(shape.numel() for shape in self.shapes), dtype=parts[0].dtype,
                                device=parts[0].device)
        self.grad = torch.zeros_like(self.flat)
        self.flat.grad = self.grad
        # views, valid for good: the optimiser and the Polyak update write `flat` in place
        self.params, self.grads = self.tensors(self.flat), self.tensors(self.grad)
        for j, part in enumerate(parts):
            self.real(self.params[j], j).copy_(part)
        self.in_features, self.out_features = self.sizes[0][2], self.sizes[-1][1]

    @classmethod
    def from_policies(cls, policies: Sequence[nn.Module], prefix: str, slope: float, squash: bool,
                      device: str) -> "StackedMLP":
        module = policies[0].get_submodule(prefix)
        names = [f"{prefix}.{name}" for name, layer in module.named_modules() if isinstance(layer, nn.Linear)]
        states = [policy.state_dict() for policy in policies]

        def stack(key: str) -> torch.Tensor:
            return torch.stack([state[key] for state in states]).to(device)

        return cls(names, [stack(f"{n}.weight") for n in names], [stack(f"{n}.bias") for n in names], slope, squash)

    def tensors(self, flat: torch.Tensor) -> list[torch.Tensor]:
        """`flat` (the parameters, their gradient, or a tensor laid out like them, e.g. an
        optimiser's moment) as the layers' padded tensors, in SB3's order (weight, bias per layer)."""
        chunks = flat.split([shape.numel() for shape in self.shapes])
        return [chunk.view(shape) for chunk, shape in zip(chunks, self.shapes)]

    def real(self, layer: torch.Tensor, j: int) -> torch.Tensor:
        """The SB3-sized part of the j-th of a padded `tensors` list (a view)."""
        return layer[tuple(slice(0, n) for n in self.sizes[j])]

    def forward(self, x: torch.Tensor, save: bool = False) -> tuple[torch.Tensor, list[torch.Tensor]]:
        """x (K, B, in) -> (K, B, out), and (`save`) what `backward` needs: each layer's padded
        input, then the padded output. (The parameters do not require gradients: nothing builds a
        graph.)"""
        last = len(self.params) // 2 - 1
        x = torch.nn.functional.pad(x, (0, self.shapes[0][2] - x.shape[-1]))
        saved = [x]
        for j in range(last + 1):
            h = stacked_linear(x, self.params[2 * j], self.params[2 * j + 1])
            if j < last:
                # in place: with a positive slope the output has the sign of the input, so the
                # backward can read it (aten's self_is_result), as autograd does for leaky_relu_
                x = torch.nn.functional.leaky_relu_(h, self.slope)
                if save:
                    saved.append(x)
        out = torch.tanh(h) if self.squash else h
        return out[..., :self.out_features], saved + [out] if save else []

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        return self.forward(x)[0]

    def backward(self, grad: torch.Tensor, saved: list[torch.Tensor], params: bool = True,
                 inputs: bool = False) -> torch.Tensor | None:
        """From the gradient of the output (K, B, out): the parameters' gradients into `grad`
        (`params`; overwritten, not accumulated) and (`inputs`) the input's gradient, returned."""
        *saved, out = saved
        grad = torch.nn.functional.pad(grad, (0, out.shape[-1] - grad.shape[-1]))
        g = torch.ops.aten.tanh_backward(grad, out) if self.squash else grad
        for j in range(len(self.params) // 2 - 1, 0, -1):
            if params:
                self._layer_gradients(j, g, saved[j])
            g_x = torch.bmm(g, self.params[2 * j])
            g = torch.ops.aten.leaky_relu_backward.grad_input(g_x, saved[j], self.slope, True, grad_input=g_x)
        if params:
            self._layer_gradients(0, g, saved[0])
        return torch.bmm(g, self.params[0])[..., :self.in_features] if inputs else None

    def _layer_gradients(self, j: int, g: torch.Tensor, x: torch.Tensor) -> None:
        """Layer j's weight and bias gradients (baddbmm(b, x, W^T)'s) from its output's gradient g
        and its input x."""
        self.grads[2 * j].copy_(torch.bmm(x.transpose(1, 2), g).transpose(1, 2))
        torch.sum(g, 1, out=self.grads[2 * j + 1])

    def state_dict(self, k: int) -> dict[str, torch.Tensor]:
        out = {}
        for j, name in enumerate(self.names):
            out[f"{name}.weight"] = self.real(self.params[2 * j], 2 * j)[k].cpu().clone()
            out[f"{name}.bias"] = self.real(self.params[2 * j + 1], 2 * j + 1)[k].cpu().clone()
        return out


def optimizer_state(optimizer: torch.optim.Optimizer, nets: Sequence[StackedMLP], k: int,
                    template: dict[str, Any]) -> dict[str, Any]:
    """Seed k's slice of the optimizer over the nets' flat parameters, in the layout of `template`
    (its SB3 optimizer's state_dict: one entry per layer tensor), so that a saved model resumes
    with its own moments."""
    def layer_values(net: StackedMLP, value: Any) -> list[Any]:
        # a moment, laid out like the parameters, as seed k's layer tensors; the step count is shared
        if not torch.is_tensor(value):
            return [value] * len(net.shapes)
        value = value.detach()
        if not value.ndim:
            return [value.cpu().clone() for _ in net.shapes]
        return [net.real(layer, j)[k].cpu().clone() for j, layer in enumerate(net.tensors(value))]

    state: dict[int, dict[str, Any]] = {}
    index = 0   # SB3's parameter index: the nets' layer tensors one after the other
    for net in nets:
        values = {key: layer_values(net, value) for key, value in optimizer.state.get(net.flat, {}).items()}
        for j in range(len(net.shapes)):
            if values:
                state[index] = {key: layers[j] for key, layers in values.items()}
            index += 1
    groups = [{**group, "lr": optimizer.param_groups[0]["lr"]} for group in template["param_groups"]]
    return {"state": state, "param_groups": groups}
