"""The actor's and critic's linear layers on oneDNN's matrix products instead of MKL's.

torch's CPU ``nn.Linear`` multiplies with MKL, which on this project's AMD machines runs the shapes of a PPO
mini-batch (6144 samples by 64 units) at a fraction of what the vector units can do; oneDNN (bundled with torch,
its kernels chosen by the CPU's instructions, not its vendor) runs the same product in less than half the time.
:func:`use_onednn` swaps an MLP's ``nn.Linear`` layers for :class:`OneDNNLinear` in place: the same parameters
under the same names (checkpoints, policy files and optimizers see no difference), a forward pass and the
backward pass's input gradient on oneDNN, with a ReLU that follows a layer folded into its product; the weight
gradient stays a plain ``torch.mm`` (oneDNN is no faster at that sum over the batch). Results equal the plain
layers' to float32 rounding, not bit for bit: the products sum in another order. :func:`plain_layers` undoes the
swap for as long as TorchScript or ONNX export needs plain modules.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import torch
from torch import nn

_POINTWISE = getattr(torch.ops.mkldnn, "_linear_pointwise", None) if hasattr(torch.ops, "mkldnn") else None


def available() -> bool:
    """True where torch has oneDNN on CPU and its fused linear op (torch's CPU wheels do)."""
    return _POINTWISE is not None and torch.backends.mkldnn.is_available()


def _linear(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None, relu: bool) -> torch.Tensor:
    return _POINTWISE(x, weight, bias, "relu" if relu else "none", [], "")


class _LinearFunction(torch.autograd.Function):
    """y = x W^T + b, and ReLU(y) where ``relu``: the forward product and the input gradient on oneDNN."""

    @staticmethod
    def forward(ctx, x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None, relu: bool) -> torch.Tensor:
        y = _linear(x, weight, bias, relu)
        ctx.relu = relu
        ctx.has_bias = bias is not None
        ctx.save_for_backward(x, weight, y if relu else None)
        return y

    @staticmethod
    def backward(ctx, grad: torch.Tensor):
        x, weight, y = ctx.saved_tensors
        if ctx.relu:
            grad = torch.ops.aten.threshold_backward(grad, y, 0)
        grad_x = _linear(grad, weight.t().contiguous(), None, False) if ctx.needs_input_grad[0] else None
        grad_w = grad.t().mm(x) if ctx.needs_input_grad[1] else None
        grad_b = grad.sum(0) if ctx.has_bias and ctx.needs_input_grad[2] else None
        return grad_x, grad_w, grad_b, None


class OneDNNLinear(nn.Linear):
    """``nn.Linear`` (same parameters) computed by oneDNN, with the ReLU after it folded in where ``relu``."""

    relu: bool = False

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if (x.device.type != "cpu" or x.dtype != torch.float32 or self.weight.dtype != torch.float32
                or torch.is_autocast_enabled("cpu")):
            y = super().forward(x)
            return torch.relu(y) if self.relu else y
        lead = x.shape[:-1]
        x = x.reshape(-1, x.shape[-1])
        if torch.is_grad_enabled() and (x.requires_grad or self.weight.requires_grad):
            y = _LinearFunction.apply(x, self.weight, self.bias, self.relu)
        else:  # rollouts (inference mode) and evaluation: no graph to record
            y = _linear(x, self.weight, self.bias, self.relu)
        return y.reshape(*lead, y.shape[-1])

    def extra_repr(self) -> str:
        return super().extra_repr() + (", relu=True" if self.relu else "")


class FoldedReLU(nn.Identity):
    """Where a ReLU stood whose work the :class:`OneDNNLinear` before it does."""


def use_onednn(model: nn.Module) -> int:
    """Swap every ``nn.Linear`` inside ``nn.Sequential`` containers of ``model`` for :class:`OneDNNLinear` in place,
    folding a ``nn.ReLU`` that directly follows one into it; returns how many layers were swapped (0 where oneDNN
    is not available: nothing changes). Parameters stay the same tensors, so an optimizer built before keeps them."""
    if not available():
        return 0
    swapped = 0
    for seq in [m for m in model.modules() if isinstance(m, nn.Sequential)]:
        names = list(seq._modules)
        for i, name in enumerate(names):
            layer = seq._modules[name]
            if type(layer) is not nn.Linear:
                continue
            layer.__class__ = OneDNNLinear  # the same module object and parameters, another forward
            nxt = seq._modules[names[i + 1]] if i + 1 < len(names) else None
            if type(nxt) is nn.ReLU:
                layer.relu = True
                seq._modules[names[i + 1]] = FoldedReLU()
            swapped += 1
    return swapped


def use_plain(model: nn.Module) -> int:
    """Undo :func:`use_onednn` in place (plain ``nn.Linear`` and ``nn.ReLU``); returns how many layers changed."""
    restored = 0
    for seq in [m for m in model.modules() if isinstance(m, nn.Sequential)]:
        names = list(seq._modules)
        for i, name in enumerate(names):
            layer = seq._modules[name]
            if not isinstance(layer, OneDNNLinear):
                continue
            if layer.relu and i + 1 < len(names) and isinstance(seq._modules[names[i + 1]], FoldedReLU):
                seq._modules[names[i + 1]] = nn.ReLU()
            layer.__dict__.pop("relu", None)
            layer.__class__ = nn.Linear
            restored += 1
    return restored


@contextlib.contextmanager
def plain_layers(*models: nn.Module) -> Iterator[None]:
    """Plain ``nn.Linear`` layers inside the block (TorchScript and ONNX export), oneDNN again after it where they
    were on oneDNN before."""
    swapped = [use_plain(m) for m in models]
    try:
        yield
    finally:
        for m, n in zip(models, swapped, strict=True):
            if n:
                use_onednn(m)
