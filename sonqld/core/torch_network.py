"""The Q-network in torch, for training and batched evaluation: see `network` for the layout.

`augment` turns batched (W, b) layers into one matrix per layer, the form SONQL trains on.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from numpy.typing import NDArray

from sonqld.core.network import Layers

TorchLayers = list[tuple[torch.Tensor, torch.Tensor]]

BIAS_DRIVE = 20.0
"""Pre-activation of each hidden layer's constant unit: tanh(20) is exactly 1.0 in float32."""


def tanh_(h: torch.Tensor) -> torch.Tensor:
    """tanh in place, as 2σ(2h) − 1: within 2e-7 of `torch.tanh` and 2.5× faster on the CPU
    (torch's tanh costs 3.4 ns an element here, its sigmoid 1 ns); exact at the constant unit
    (σ(2·BIAS_DRIVE) rounds to 1)."""
    return torch.sigmoid(h.mul_(2.0), out=h).mul_(2.0).sub_(1.0)


def forward_torch(layers: TorchLayers, x: torch.Tensor) -> torch.Tensor:
    """The same forward pass in torch, for batched layers (T, out, in) and x (T, N, in)."""
    h = x
    for i, (w, b) in enumerate(layers):
        h = torch.baddbmm(b.unsqueeze(1), h, w.transpose(1, 2))
        if i < len(layers) - 1:
            h = torch.tanh(h)
    return h[..., 0]


def to_torch(layers: Layers, device: torch.device | str = "cpu") -> TorchLayers:
    return [(torch.tensor(w, device=device), torch.tensor(b, device=device)) for w, b in layers]


def augment(layers: Layers, device: torch.device | str = "cpu") -> list[torch.Tensor]:
    """Batched layers as augmented matrices (T, in + 1, out) for fast training and evaluation.

    The last input row holds the bias, and every hidden layer carries one extra constant unit
    (tanh(BIAS_DRIVE) = 1, with zero gradient) that feeds the next layer's bias. A layer is
    then one batched matmul: on hundreds of tiny per-trial networks that is several times
    faster than a matmul followed by a broadcast bias add. Inputs get a trailing 1 column.
    """
    augmented = []
    for i, (w, b) in enumerate(layers):
        wa = np.concatenate([np.swapaxes(w, 1, 2), b[:, None, :]], axis=1)
        if i < len(layers) - 1:
            constant_unit = np.zeros((*wa.shape[:2], 1), np.float32)
            constant_unit[:, -1] = BIAS_DRIVE
            wa = np.concatenate([wa, constant_unit], axis=2)
        augmented.append(torch.tensor(np.ascontiguousarray(wa), device=device))
    return augmented


def unaugment(augmented: list[torch.Tensor]) -> Layers:
    """Back to plain batched (W, b) layers (copies)."""
    return unaugment_arrays([wa.detach().cpu().numpy() for wa in augmented])


def unaugment_views(augmented: Sequence[NDArray[np.float32]]) -> Layers:
    """The (W, b) layers of augmented numpy arrays (T, in + 1, out), as views of them."""
    layers: Layers = []
    for i, a in enumerate(augmented):
        if i < len(augmented) - 1:
            a = a[:, :, :-1]  # not the constant unit
        layers.append((np.swapaxes(a[:, :-1], 1, 2), a[:, -1]))
    return layers


def unaugment_arrays(augmented: Sequence[NDArray[np.float32]]) -> Layers:
    """`unaugment` of the augmented layers as numpy arrays (T, in + 1, out): C-contiguous
    copies."""
    return [(np.ascontiguousarray(w), b.copy()) for w, b in unaugment_views(augmented)]


def forward_augmented(weights: list[torch.Tensor], inputs: torch.Tensor) -> list[torch.Tensor]:
    """Every layer's output for augmented inputs (T, N, in + 1), input first; the last is Q."""
    activations = [inputs]
    for i, w in enumerate(weights):
        h = torch.bmm(activations[-1], w)
        activations.append(tanh_(h) if i < len(weights) - 1 else h)
    return activations


def q_all_actions(
    weights: list[torch.Tensor], states: torch.Tensor, scaled_actions: torch.Tensor
) -> torch.Tensor:
    """Q(s, a) for every discretised action: states [s, 1] (T, N, S + 1) → (T, N, A).

    The first layer is folded once per call into one matrix whose column blocks are the
    hidden units for each action (the action only shifts their bias), so the N·A inputs are
    never materialised: [s, 1] @ W₁ gives (T, N, A·H), which is (T, N·A, H) as a free view.
    """
    w1, *rest = weights
    n_nets, n, _ = states.shape
    state_rows, action_row, bias_row = w1[:, :-2], w1[:, -2:-1], w1[:, -1:]
    biases = bias_row + scaled_actions.view(-1, 1, 1, 1) * action_row  # (A, T, 1, H)
    folded = torch.cat(
        [torch.cat([state_rows, b], dim=1) for b in biases.unbind(0)], dim=2
    )  # (T, S + 1, A·H)
    h = torch.bmm(states, folded)
    h = h.view(n_nets, n * scaled_actions.numel(), w1.shape[2])
    if rest:
        h = forward_augmented(rest, tanh_(h))[-1]
    return h.view(n_nets, n, scaled_actions.numel())
