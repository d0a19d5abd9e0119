"""Per-member optimisers over member-major parameters (K, P): torch.optim's Adam, RMSprop and
SGD with each member's own learning rate, step count and optimiser kind, bit for bit.

torch.optim takes one scalar learning rate per parameter group; a population needs one per
member. These steps redo torch.optim's single-tensor CPU arithmetic (what it runs on CPU
tensors: neither foreach nor fused) with the per-member scalars as float32 columns, in the
operation order that reproduces torch's kernels (measured bit for bit, bench/invariance.py):
  * Adam: m.lerp_(g, 1 - beta1); v.mul_(beta2).addcmul_(g, g, value=1 - beta2);
    denom = (sqrt(v) / sqrt(1 - beta2^t)) + eps, then param += (-(lr / (1 - beta1^t)) * m) / denom,
    which is addcdiv's (value * t1) / t2; lr / (1 - beta1^t) and sqrt(1 - beta2^t) in float64
    per member, as torch computes them in Python, then rounded to float32 as its kernels do;
  * RMSprop (alpha 0.99, eps 1e-8): v.mul_(alpha).addcmul_(g, g, value=1 - alpha);
    param += (-lr * g) / (sqrt(v) + eps);
  * SGD (no momentum): param + g * (-lr) as one fused multiply-add (torch.add(alpha=) is an FMA
    on AVX2; addcmul with a tensor factor is the same FMA, two roundings are not).
A member takes a step only when it is active; the others keep their parameters, moments and
step counts. With zero gradients on a member's padding and zero moments there, every kind's
step there is exactly zero, so the padding stays zero.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np
import torch

KINDS = ("Adam", "RMSprop", "SGD")
# torch.optim's defaults, which SB3 (and hpo.agents) leave as they are
ADAM_BETAS, ADAM_EPS = (0.9, 0.999), 1e-8
RMSPROP_ALPHA, RMSPROP_EPS = 0.99, 1e-8


class MemberOptimizer:
    """One optimiser step per active member over `flat` (K, P) with gradients `flat.grad`."""

    def __init__(self, flat: torch.Tensor, kinds: Sequence[str]):
        unknown = sorted(set(kinds) - set(KINDS))
        if unknown:
            raise ValueError(f"optimizer {unknown[0]!r}: choose one of {', '.join(KINDS)}")
        if len(kinds) != flat.shape[0]:
            raise ValueError(f"{len(kinds)} optimizer kinds for {flat.shape[0]} members")
        self.flat, self.kinds = flat, list(kinds)
        self.exp_avg = torch.zeros_like(flat)       # Adam's m
        self.exp_avg_sq = torch.zeros_like(flat)    # Adam's v, RMSprop's square average
        self.steps = np.zeros(len(kinds), dtype=np.int64)

    def step(self, learning_rates: np.ndarray, active: np.ndarray) -> None:
        """One step of each active member k with learning rate learning_rates[k] (float64)."""
        for kind in KINDS:
            members = [k for k in np.flatnonzero(active) if self.kinds[k] == kind]
            if not members:
                continue
            self.steps[members] += 1
            lr = np.asarray(learning_rates, dtype=np.float64)[members]
            everyone = len(members) == len(self.kinds)
            rows = None if everyone else torch.as_tensor(members, device=self.flat.device)
            take = (lambda t: t) if everyone else (lambda t: t.index_select(0, rows))
            param, grad = take(self.flat), take(self.flat.grad)
            if kind == "Adam":
                m, v = take(self.exp_avg), take(self.exp_avg_sq)
                self._adam(param, grad, m, v, lr, self.steps[members])
                moments = [(self.exp_avg, m), (self.exp_avg_sq, v)]
            elif kind == "RMSprop":
                v = take(self.exp_avg_sq)
                v.mul_(RMSPROP_ALPHA).addcmul_(grad, grad, value=1 - RMSPROP_ALPHA)
                param.add_(grad.mul(self._column(-lr)).div_(v.sqrt().add_(RMSPROP_EPS)))
                moments = [(self.exp_avg_sq, v)]
            else:
                param.addcmul_(grad, self._column(-lr))
                moments = []
            if not everyone:   # the rows were copies: write them back
                for full, part in [(self.flat, param), *moments]:
                    full.index_copy_(0, rows, part)

    def _adam(self, param, grad, m, v, lr: np.ndarray, steps: np.ndarray) -> None:
        beta1, beta2 = ADAM_BETAS
        m.lerp_(grad, 1 - beta1)
        v.mul_(beta2).addcmul_(grad, grad, value=1 - beta2)
        # Python floats, as torch.optim computes them
        step_sizes = [-(rate / (1 - beta1 ** float(step))) for rate, step in zip(lr.tolist(), steps.tolist())]
        bias_correction2_sqrt = [(1 - beta2 ** float(step)) ** 0.5 for step in steps.tolist()]
        denom = (v.sqrt() / self._column(bias_correction2_sqrt)).add_(ADAM_EPS)
        param.add_(m.mul(self._column(step_sizes)).div_(denom))

    def _column(self, values: np.ndarray) -> torch.Tensor:
        """Per-member float64 scalars as a float32 column (n, 1), as torch's kernels round them."""
        return torch.as_tensor(np.asarray(values, dtype=np.float64), device=self.flat.device).float()[:, None]

    def member_state(self, k: int) -> dict[str, torch.Tensor | int]:
        """Member k's step count and moments (rows of the member-major layout)."""
        return {"step": int(self.steps[k]), "exp_avg": self.exp_avg[k].clone(),
                "exp_avg_sq": self.exp_avg_sq[k].clone()}
